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
The file holds no order of its own, so layers whose names carry no number (or the same numbers) are
refused rather than put in alphabetical order. Every array the policy uses must be floating point and
finite once narrowed to float32.
"""

from __future__ import annotations

import re
import stat
from pathlib import Path
from typing import Any

import numpy as np

from evagate.errors import InputError
from evagate.importing import LOG_STD_RANGE
from evagate.runtime.safe_files import as_float32

MAX_SAFETENSORS_BYTES = 1024 * 1024 * 1024
SB3_POLICY, SB3_ACTION = "mlp_extractor.policy_net.", "action_net."
SB3_VALUE = ("mlp_extractor.value_net.", "value_net.")


def _numbered(name: str) -> tuple:
    """Order names by the numbers in them, as a model lists its layers (2 before 10)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The file's named arrays, as stored (`policy_array` checks and narrows the ones a policy uses)."""
    try:
        from safetensors.numpy import load
    except ImportError:
        raise InputError("importing safetensors needs its extra: pip install 'evagate[safetensors]'") from None

    info = path.stat()
    if not stat.S_ISREG(info.st_mode):  # a pipe or a device would be read forever
        raise InputError("is not a regular file", file=str(path))
    if info.st_size > MAX_SAFETENSORS_BYTES:
        raise InputError(f"is {info.st_size} bytes, over the {MAX_SAFETENSORS_BYTES}-byte limit", file=str(path))
    try:
        arrays = load(path.read_bytes())
    except Exception as exc:
        raise InputError(f"is not a safetensors file ({' '.join(str(exc).split())[:120]})", file=str(path)) from None
    return dict(arrays)


def policy_array(arrays: dict[str, np.ndarray], name: str, path: Path) -> np.ndarray:
    """`arrays[name]` as float32, refused unless it is floating point and finite as float32 (a
    float64 1e39 is infinite there)."""
    array = np.asarray(arrays[name])
    if array.dtype.kind != "f":
        raise InputError(f"holds {array.dtype} values, not floating point", file=str(path), field=name)
    narrowed = as_float32(array)
    if not np.all(np.isfinite(narrowed)):
        raise InputError("holds NaN or infinite values (as float32)", file=str(path), field=name)
    return narrowed


def _in_numbered_order(bases: list[str], path: Path) -> list[str]:
    """`bases` in the order of the numbers in their names; refused where the names do not give one."""
    numbers = {base: tuple(int(n) for n in re.findall(r"\d+", base)) for base in bases}
    if len(bases) > 1:
        unnumbered = [base for base in bases if not numbers[base]]
        if unnumbered:
            raise InputError(
                f"layer names {unnumbered} carry no number, so the file gives no order for its layers "
                "(name them by position, as nn.Sequential does: 0.weight, 1.weight, ...)",
                file=str(path),
                field=unnumbered[0],
            )
        seen: dict[tuple[int, ...], str] = {}
        for base in bases:
            if numbers[base] in seen:
                raise InputError(
                    f"layers {seen[numbers[base]]} and {base} carry the same numbers, so the file gives no order "
                    "for its layers",
                    file=str(path),
                    field=base,
                )
            seen[numbers[base]] = base
    return sorted(bases, key=_numbered)


def dense_layers(
    arrays: dict[str, np.ndarray], layout: str, prefix: str, path: Path
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The policy's (weights `[in, out]`, bias `[out]`) pairs, in order."""
    where = {"file": str(path)}
    names = [name for name in arrays if name.startswith(prefix)]
    if layout == "torch":
        if not prefix and any(name.startswith(SB3_ACTION) for name in names):  # Stable-Baselines3's MlpPolicy
            hidden = {n.rsplit(".", 1)[0] for n in names if n.startswith(SB3_POLICY) and n.endswith(".weight")}
            bases = _in_numbered_order(list(hidden), path) + ["action_net"]
        else:
            found = {n.rsplit(".", 1)[0] for n in names if n.endswith(".weight") and not n.startswith(SB3_VALUE)}
            bases = _in_numbered_order(list(found), path)
        pairs = []
        for base in bases:
            if f"{base}.weight" not in arrays or np.ndim(arrays[f"{base}.weight"]) != 2:
                raise InputError(f"has no 2-D {base}.weight", **where, field=base)
            weight = policy_array(arrays, f"{base}.weight", path)
            bias = policy_array(arrays, f"{base}.bias", path) if f"{base}.bias" in arrays else None
            pairs.append((weight.T, bias if bias is not None else np.zeros(weight.shape[0], np.float32)))
    elif layout == "flax":
        found = {re.split(r"[./]kernel$", n)[0] for n in names if re.search(r"[./]kernel$", n)}
        pairs = []
        for base in _in_numbered_order(list(found), path):
            if f"{base}/kernel" in arrays and f"{base}.kernel" in arrays:
                raise InputError(f"holds both {base}/kernel and {base}.kernel", **where, field=base)
            sep = "/" if f"{base}/kernel" in arrays else "."
            if np.ndim(arrays[f"{base}{sep}kernel"]) != 2:
                raise InputError(f"{base}{sep}kernel is not 2-D", **where, field=base)
            kernel = policy_array(arrays, f"{base}{sep}kernel", path)
            bias = policy_array(arrays, f"{base}{sep}bias", path) if f"{base}{sep}bias" in arrays else None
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
        name = f"{prefix}log_std" if f"{prefix}log_std" in arrays else "log_std"
        if name not in arrays or np.shape(arrays[name]) != (actions,):
            raise InputError(f"a Gaussian policy needs log_std [{actions}]", file=str(path), field="log_std")
        log_std = policy_array(arrays, name, path)
        low, high = LOG_STD_RANGE
        if not np.all((log_std >= low) & (log_std <= high)):
            raise InputError(
                f"must be log standard deviations in [{low:g}, {high:g}], not {log_std.tolist()}",
                file=str(path),
                field=name,
            )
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
