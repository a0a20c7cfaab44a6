"""Exported kernels (`jax.export`): a repeated command loads a kernel's StableHLO instead of tracing
the environment and policy again, which is most of a warm `evagate assess` once XLA's own output
comes from the compilation cache.

A kernel is stored under a key that covers what it computes: its name and settings, the tree
structure, shapes and dtypes of its arguments, the JAX, jaxlib and gymnax versions, and a hash of
evagate's own source, so an edited evagate never loads a stale kernel. Exports live beside the
compilation cache (`compile_cache.configure` names the folder) and share its trust: only the CLI
turns them on.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import uuid
from pathlib import Path
from typing import Any, Callable

EXPORT_ENV = "EVAGATE_EXPORT_DIR"


@functools.lru_cache(maxsize=1)
def _code_identity() -> str:
    import importlib.metadata

    sha = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        sha.update(str(path.relative_to(package)).encode())
        sha.update(path.read_bytes())
    for name in ("jax", "jaxlib", "gymnax"):
        try:
            sha.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            sha.update(f"{name}=none".encode())
    return sha.hexdigest()


def exported_call(fn: Callable, args: tuple, name: dict[str, Any]) -> Callable[[], Any] | None:
    """A thunk that runs `fn(*args)` through a stored export (made and stored on first use), or None
    when exports are off. `name`: JSON-able settings that, with the arguments' structure, fix the
    computation."""
    directory = os.environ.get(EXPORT_ENV)
    if not directory:
        return None
    import jax
    import numpy as np
    from jax import export

    leaves, treedef = jax.tree_util.tree_flatten(args)
    arrays = [leaf if hasattr(leaf, "dtype") else np.asarray(leaf) for leaf in leaves]  # Python scalars too
    signature = [[list(array.shape), str(array.dtype)] for array in arrays]
    key = hashlib.sha256(json.dumps([name, str(treedef), signature, _code_identity()], sort_keys=True,
                                    default=str).encode()).hexdigest()
    path = Path(directory) / f"{key[:32]}.jaxexport"
    try:
        if path.exists():
            exported = export.deserialize(bytearray(path.read_bytes()))
        else:
            flat = jax.jit(lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs)))
            exported = export.export(flat)(*leaves)
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
            tmp.write_bytes(exported.serialize())
            os.replace(tmp, path)
    except Exception:  # a damaged file or an export JAX cannot make: trace as usual, never fail the command
        path.unlink(missing_ok=True)
        return None
    return lambda: exported.call(*leaves)
