"""safetensors weights as policy bundles (`evagate import safetensors`).

safetensors holds named arrays and nothing else (no code, unlike a pickled state dict), so a file
from elsewhere is data. The policy is the chain of dense layers its names describe:

- `torch` layout: `NAME.weight [out, in]` and `NAME.bias [out]` per `nn.Linear`, in the order of
  their names' numbers. Stable-Baselines3's default `MlpPolicy` is found by its names: the layers
  `mlp_extractor.policy_net.*`, then `action_net`, and a `log_std [A]` for Gaussian policies; the
  value network (`mlp_extractor.value_net.*`, `value_net`) is not the policy and is left out.
- `flax` layout: `NAME/kernel [in, out]` and `NAME/bias [out]` (or `.` as the separator), in the
  order of their names' numbers (`Dense_0`, `Dense_1`, ...), and `log_std` for Gaussian policies.
`--prefix` keeps only the arrays under one name (a flax actor-critic's `actor`, say). The hidden
layers' activation is not stored in the file: `--activation` (Stable-Baselines3's default: tanh).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from evagate.errors import InputError

MAX_SAFETENSORS_BYTES = 1024 * 1024 * 1024
SB3_POLICY, SB3_ACTION = "mlp_extractor.policy_net.", "action_net."
SB3_VALUE = ("mlp_extractor.value_net.", "value_net.")


def _numbered(name: str) -> tuple:
    """Order names by the numbers in them, as a model lists its layers (2 before 10)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        from safetensors.numpy import load
    except ImportError:
        raise InputError("importing safetensors needs its extra: pip install 'evagate[safetensors]'") from None

    size = path.stat().st_size
    if size > MAX_SAFETENSORS_BYTES:
        raise InputError(f"is {size} bytes, over the {MAX_SAFETENSORS_BYTES}-byte limit", file=str(path))
    try:
        arrays = load(path.read_bytes())
    except Exception as exc:
        raise InputError(f"is not a safetensors file ({' '.join(str(exc).split())[:120]})", file=str(path)) from None
    return {name: np.asarray(array, dtype=np.float32) for name, array in arrays.items()}


def dense_layers(
    arrays: dict[str, np.ndarray], layout: str, prefix: str, path: Path
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The policy's (weights `[in, out]`, bias `[out]`) pairs, in order."""
    where = {"file": str(path)}
    names = [name for name in arrays if name.startswith(prefix)]
    if layout == "torch":
        if not prefix and any(name.startswith(SB3_ACTION) for name in names):  # Stable-Baselines3's MlpPolicy
            bases = sorted(
                {n.rsplit(".", 1)[0] for n in names if n.startswith(SB3_POLICY) and n.endswith(".weight")},
                key=_numbered,
            ) + ["action_net"]
        else:
            bases = sorted(
                {n.rsplit(".", 1)[0] for n in names if n.endswith(".weight") and not n.startswith(SB3_VALUE)},
                key=_numbered,
            )
        pairs = []
        for base in bases:
            weight, bias = arrays.get(f"{base}.weight"), arrays.get(f"{base}.bias")
            if weight is None or weight.ndim != 2:
                raise InputError(f"has no 2-D {base}.weight", **where, field=base)
            pairs.append((weight.T, bias if bias is not None else np.zeros(weight.shape[0], np.float32)))
    elif layout == "flax":
        kernels = sorted({re.split(r"[./]kernel$", n)[0] for n in names if re.search(r"[./]kernel$", n)}, key=_numbered)
        pairs = []
        for base in kernels:
            sep = "/" if f"{base}/kernel" in arrays else "."
            kernel, bias = arrays[f"{base}{sep}kernel"], arrays.get(f"{base}{sep}bias")
            if kernel.ndim != 2:
                raise InputError(f"{base}{sep}kernel is not 2-D", **where, field=base)
            pairs.append((kernel, bias if bias is not None else np.zeros(kernel.shape[1], np.float32)))
    else:
        raise InputError(f"'{layout}' is not a layout (torch, flax)", field="--layout")
    if not pairs:
        raise InputError(f"holds no dense layers under '{prefix}' in the {layout} layout", **where)
    for index, ((w, b), nxt) in enumerate(zip(pairs, pairs[1:] + [None], strict=True)):
        if b.shape != (w.shape[1],):
            raise InputError(f"layer {index}: bias {b.shape} for {w.shape[1]} outputs", **where)
        if nxt is not None and nxt[0].shape[0] != w.shape[1]:
            raise InputError(
                f"layer {index} gives {w.shape[1]} values, layer {index + 1} takes {nxt[0].shape[0]}", **where
            )
    return pairs


def import_safetensors(
    path: str | Path,
    *,
    kind: str,
    layout: str,
    env: str,
    out: str | Path,
    activation: str = "tanh",
    prefix: str = "",
    deterministic: bool = False,
    assessment_env: str | None = None,
    overwrite: bool = False,
) -> Any:
    """Bundle the MLP policy whose weights are at `path` (`kind`: categorical-mlp or gaussian-mlp)."""
    import hashlib

    from evagate.bundle import from_params
    from evagate.envs.registry import make_env
    from evagate.nets.layered import ACTIVATIONS

    path = Path(path)
    if kind not in ("categorical-mlp", "gaussian-mlp"):
        raise InputError(f"'{kind}' is not categorical-mlp or gaussian-mlp", field="--kind")
    if activation not in ACTIVATIONS:
        raise InputError(f"'{activation}' is not one of {sorted(ACTIVATIONS)}", field="--activation")
    arrays = read_arrays(path)
    pairs = dense_layers(arrays, layout, prefix, path)
    adapter = make_env(env)
    space = adapter.action_space
    if (kind == "gaussian-mlp") != (space.kind == "continuous"):
        raise InputError(f"--kind {kind} does not fit {env}'s {space.kind} actions", field="--kind")
    actions = int(space.n or 0) if space.kind == "discrete" else int(np.prod(space.shape))
    width = int(np.prod(adapter.observation_shape))
    if pairs[0][0].shape[0] != width or pairs[-1][0].shape[1] != actions:
        raise InputError(
            f"its layers map {pairs[0][0].shape[0]} inputs to {pairs[-1][0].shape[1]} outputs; {env} has {width} "
            f"observation values and {actions} actions",
            file=str(path),
        )
    params: dict[str, Any] = {"layers": {str(i): {"w": w, "b": b} for i, (w, b) in enumerate(pairs)}}
    config: dict[str, Any] = {
        "observation_shape": list(adapter.observation_shape),
        "sizes": [int(w.shape[1]) for w, _ in pairs],
        "activations": [activation] * (len(pairs) - 1) + ["identity"],
        "deterministic": deterministic,
    }
    if kind == "gaussian-mlp":
        log_std = arrays.get(f"{prefix}log_std", arrays.get("log_std"))
        if log_std is None or log_std.shape != (actions,):
            raise InputError(f"a Gaussian policy needs log_std [{actions}]", file=str(path), field="log_std")
        params["log_std"] = log_std
        policy_kind = "layered-gaussian"
    else:
        policy_kind = "layered-categorical"
    made_by = {
        "from": "safetensors",
        "file": path.name,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "layout": layout,
        "prefix": prefix,
    }
    return from_params(
        policy_kind,
        config,
        params,
        env=env,
        out=out,
        assessment_env=assessment_env,
        made_by=made_by,
        overwrite=overwrite,
    )
