"""evagate: deployment gating for RL policies with Evaluation-Aware RL (EvA-RL).

The Python API (docs/python-api.md) is `evagate.assess`, `assess_many`, `verify`, `fit`,
`calibrate` and `train`, the commands as functions that return records. Importing the package is
cheap: JAX is only imported by the modules that compute, when they are first used.
"""

from __future__ import annotations

from typing import Any

from evagate.version import __version__

API = ("assess", "assess_many", "verify", "fit", "calibrate", "train", "training_spec", "suite_context")
__all__ = ["__version__", *API]


def __getattr__(name: str) -> Any:
    if name in API:
        from evagate import api

        return getattr(api, name)
    raise AttributeError(f"module 'evagate' has no attribute {name!r}")
