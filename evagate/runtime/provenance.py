"""What produced a result: library versions and timestamps (no JAX import needed)."""

from __future__ import annotations

import datetime
import importlib.metadata

TRACKED = ("evagate", "jax", "jaxlib", "flax", "optax", "gymnax", "orbax-checkpoint", "numpy")
# Integrations whose code can produce a number a record holds (Brax and MuJoCo environments,
# gymnasium's host-side ones, ONNX and safetensors imports): recorded where installed.
OPTIONAL = ("chex", "brax", "mujoco", "mujoco-mjx", "gymnasium", "onnx", "onnxruntime", "safetensors")


def library_versions() -> dict[str, str]:
    versions = {}
    for name in TRACKED + OPTIONAL:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            if name in TRACKED:
                versions[name] = "not installed"
    return versions


def utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
