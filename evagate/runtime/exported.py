"""Exported kernels (`jax.export`): a repeated command loads a kernel's StableHLO instead of tracing
the environment and policy again, which is most of a warm `evagate assess` once XLA's own output
comes from the compilation cache.

A kernel is stored under a key that covers what it computes: its name and settings, the tree
structure, shapes and dtypes of its arguments, the versions of every package whose code is traced
(`TRACED_PACKAGES`) and a hash of evagate's own source, so an edited evagate never loads a stale
kernel. The file is named by that key and by the SHA-256 of its own bytes, checked before it is
used: a file that was replaced or damaged is removed and the kernel traced again and stored anew,
as is one that deserializes but fails when called. Exports live beside the compilation cache
(`compile_cache.configure` names the folder) and share its trust: only the CLI turns them on, and
only in a folder that the user owns and nobody else can write (`compile_cache.choose_cache`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evagate.runtime.atomic import hidden_sibling

EXPORT_ENV = "EVAGATE_EXPORT_DIR"


# Packages whose Python code runs while a kernel is traced (environments, networks, optimizers).
TRACED_PACKAGES = ("jax", "jaxlib", "gymnax", "flax", "optax", "chex", "brax", "mujoco", "mujoco-mjx", "numpy")


# The whole evagate package, not this module's folder: environments, policies and rollouts are
# traced into the kernels from modules all over it.
PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def source_identity(package: Path) -> str:
    """SHA-256 over every Python file under `package`, by relative path and content."""
    sha = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        sha.update(str(path.relative_to(package)).encode())
        sha.update(path.read_bytes())
    return sha.hexdigest()


@functools.lru_cache(maxsize=1)
def code_identity() -> str:
    import importlib.metadata

    sha = hashlib.sha256(source_identity(PACKAGE_ROOT).encode())
    for name in TRACED_PACKAGES:
        try:
            sha.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            sha.update(f"{name}=none".encode())
    return sha.hexdigest()


def _stored(directory: Path, key: str):
    """The export stored for `key` whose bytes match the hash in its name, or None (any other
    file for the key is removed)."""
    from jax import export

    for path in sorted(directory.glob(f"{key}-*.jaxexport")):
        data = path.read_bytes()
        if path.name == f"{key}-{hashlib.sha256(data).hexdigest()[:32]}.jaxexport":
            try:
                return export.deserialize(bytearray(data))
            except Exception:  # damaged inside a matching name: traced again below
                pass
        path.unlink(missing_ok=True)
    return None


def _store(directory: Path, key: str, exported) -> None:
    data = exported.serialize()
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = directory / f"{key}-{hashlib.sha256(data).hexdigest()[:32]}.jaxexport"
    tmp = hidden_sibling(path, f"{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


@functools.lru_cache(maxsize=64)
def _loaded(directory: str, key: str) -> Callable:
    """The export stored for `key`, jitted: loaded and compiled once per process, however many
    gates a process runs (a batch, a benchmark). Raises LookupError when none is stored (not cached)."""
    import jax

    stored = _stored(Path(directory), key)
    if stored is None:
        raise LookupError(key)
    return jax.jit(stored.call)


def _drop(directory: Path, key: str) -> None:
    for path in directory.glob(f"{key}-*.jaxexport"):
        path.unlink(missing_ok=True)


def exported_call(fn: Callable, args: tuple, name: dict[str, Any]) -> Callable[[], Any] | None:
    """A thunk that runs `fn(*args)` through a stored export (made and stored on first use), or None
    when exports are off. `name`: JSON-able settings that, with the arguments' structure, fix the
    computation. An export that cannot be made, loaded or called never fails the command: the thunk
    traces `fn` again (and stores the new export) instead."""
    directory = os.environ.get(EXPORT_ENV)
    if not directory:
        return None
    import jax
    import numpy as np
    from jax import export

    folder = Path(directory)
    leaves, treedef = jax.tree_util.tree_flatten(args)
    arrays = [leaf if hasattr(leaf, "dtype") else np.asarray(leaf) for leaf in leaves]  # Python scalars too
    signature = [[list(array.shape), str(array.dtype)] for array in arrays]
    key = hashlib.sha256(
        json.dumps([name, str(treedef), signature, code_identity()], sort_keys=True, default=str).encode()
    ).hexdigest()[:32]

    def fresh():
        flat = jax.jit(lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs)))
        made = export.export(flat)(*leaves)
        _store(folder, key, made)
        return made

    def run():
        try:
            return _loaded(str(folder), key)(*leaves)
        except (LookupError, OSError):  # not stored yet
            pass
        except Exception:  # deserializes but does not run: traced again below
            _drop(folder, key)
            _loaded.cache_clear()
        try:
            made = fresh()
        except Exception:  # an export JAX cannot make or store: trace as usual
            _drop(folder, key)
            return fn(*args)
        try:
            return _loaded(str(folder), key)(*leaves)  # the copy just stored, compiled once for the process
        except Exception:
            return made.call(*leaves)

    return run
