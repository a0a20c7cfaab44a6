"""What produced a result: library versions and timestamps (no JAX import needed)."""

from __future__ import annotations

import datetime
import importlib.metadata

TRACKED = ("evagate", "jax", "jaxlib", "flax", "optax", "gymnax", "orbax-checkpoint", "numpy")


def library_versions() -> dict[str, str]:
    versions = {}
    for name in TRACKED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
