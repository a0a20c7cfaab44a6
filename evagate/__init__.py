"""evagate: deployment gating for RL policies with Evaluation-Aware RL (EvA-RL).

The Python API (docs/python-api.md) is `evagate.assess`, `assess_many`, `verify`, `fit`,
`calibrate` and `train`, the commands as functions that return records. Importing the package is
cheap: JAX is only imported by the modules that compute, when they are first used.
"""

from __future__ import annotations

import types
from typing import Any

from evagate import train as _train_package
from evagate.version import __version__

API = ("assess", "assess_many", "verify", "fit", "calibrate", "train", "training_spec", "suite_context")
__all__ = ["__version__", *API]


def __getattr__(name: str) -> Any:
    if name in API:
        from evagate import api

        return getattr(api, name)
    raise AttributeError(f"module 'evagate' has no attribute {name!r}")


class _CallableTrainPackage(types.ModuleType):
    """`evagate.train` is both the training package and the API's `train` function. Python binds a
    package to its parent's attribute once it is imported, over any function of that name, so the
    package is imported here (its modules, and JAX, load only when used) and made callable."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from evagate import api

        return api.train(*args, **kwargs)


_train_package.__class__ = _CallableTrainPackage
