"""ONNX graphs as policy bundles (`evagate import onnx`, the `[onnx]` extra).

The file is data: it is parsed by `onnx` (protobuf), checked, and never run as code. Refused as bad
input: a file over the size limit, one that is not a valid ONNX model, tensors stored outside the
file (external data), local functions, and any operator outside the standard ONNX domain (a custom
operator would need a library from elsewhere). A graph that is a chain of dense layers (Gemm, or
MatMul + Add, with Relu, Tanh, Sigmoid, Elu, LeakyRelu, Softplus or an identity between them, an
optional Flatten / Reshape in front and an optional Softmax at the end) becomes a native
`layered-*` kind that runs inside the jitted assessment; any other graph keeps its bytes and runs
on the host through onnxruntime (`onnx-*` kinds, `evagate.nets.onnx_policy`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evagate.errors import InputError
from evagate.importing import LOG_STD_RANGE, PROBS_TOLERANCE

MAX_ONNX_BYTES = 256 * 1024 * 1024
ACTIVATION_OPS = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "Elu": "elu", "Softplus": "softplus"}
FLATTEN_OPS = {"Flatten", "Reshape"}  # allowed on the input only


@dataclass(frozen=True)
class Layers:
    """A dense chain read from a graph: weights `[in, out]`, biases `[out]`, activation after each."""

    weights: list[np.ndarray]
    biases: list[np.ndarray]
    activations: list[str]
    softmax: bool  # the graph ends in a Softmax: its output is probabilities


def load_checked(path: Path) -> tuple[Any, bytes]:
    """The model, parsed and checked against the rules above (`evagate.nets.onnx_policy.check_graph`),
    and the file's bytes."""
    from evagate.nets.onnx_policy import GraphRefused, check_graph

    if not path.is_file():
        raise InputError("is a folder, not an ONNX file" if path.is_dir() else "no such file", file=str(path))
    size = path.stat().st_size
    if size > MAX_ONNX_BYTES:
        raise InputError(f"is {size} bytes, over the {MAX_ONNX_BYTES}-byte limit", file=str(path))
    raw = path.read_bytes()
    try:
        return check_graph(raw), raw
    except GraphRefused as refused:
        raise InputError(str(refused), file=str(path), field=refused.field) from None


def _row_bias(bias: np.ndarray, width: int) -> np.ndarray | None:
    """A bias added to `[N, width]` rows as `[width]`: one value, `[width]` or `[1, width]`. Any other
    shape (one that adds an axis, or does not broadcast) is not a dense layer's: None."""
    bias = np.asarray(bias, dtype=np.float32)
    if bias.ndim > 2 or (bias.ndim == 2 and bias.shape[0] != 1) or bias.shape[-1:] not in ((), (1,), (width,)):
        return None
    return np.broadcast_to(bias.reshape(-1), (width,)).copy()


def dense_chain(model: Any) -> Layers | None:
    """The graph as a chain of dense layers, or None when it is anything else."""
    from onnx import numpy_helper

    constants = {tensor.name: numpy_helper.to_array(tensor) for tensor in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].HasField("t"):
            constants[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    inputs = [i.name for i in model.graph.input if i.name not in constants]
    if len(model.graph.output) != 1 or len(inputs) != 1:
        return None
    current, softmax = inputs[0], False
    weights: list[np.ndarray] = []
    biases: list[np.ndarray] = []
    activations: list[str] = []
    pending: np.ndarray | None = None  # a MatMul's weights, waiting for its Add
    for node in model.graph.node:
        if node.op_type == "Constant":
            continue
        if softmax:
            return None  # nothing may follow the Softmax
        others = [name for name in node.input if name != current]
        if current not in node.input:
            return None
        attrs = {a.name: a for a in node.attribute}
        if node.op_type == "Identity" or (node.op_type in FLATTEN_OPS and not weights and pending is None):
            pass  # the layers flatten the observation themselves
        elif (
            node.op_type == "Gemm"
            and pending is None
            and len(node.input) in (2, 3)
            and all(name in constants for name in node.input[1:])
        ):
            alpha = attrs["alpha"].f if "alpha" in attrs else 1.0
            beta = attrs["beta"].f if "beta" in attrs else 1.0
            if node.input[0] != current or ("transA" in attrs and attrs["transA"].i):
                return None
            w = constants[node.input[1]].astype(np.float32)
            if w.ndim != 2:
                return None
            w = w.T if "transB" in attrs and attrs["transB"].i else w
            b = _row_bias(constants[node.input[2]], w.shape[1]) if len(node.input) > 2 else np.zeros(w.shape[1])
            if b is None:
                return None
            weights.append(alpha * w)
            biases.append((beta * b).astype(np.float32))
            activations.append("identity")
        elif node.op_type == "MatMul" and pending is None and len(others) == 1 and others[0] in constants:
            if node.input[0] != current or constants[others[0]].ndim != 2:
                return None
            pending = constants[others[0]].astype(np.float32)
        elif node.op_type == "Add" and pending is not None and len(others) == 1 and others[0] in constants:
            bias = _row_bias(constants[others[0]], pending.shape[1])
            if bias is None:
                return None
            weights.append(pending)
            biases.append(bias.astype(np.float32))
            activations.append("identity")
            pending = None
        elif node.op_type in ACTIVATION_OPS and weights and pending is None and activations[-1] == "identity":
            if node.op_type == "Elu" and abs((attrs["alpha"].f if "alpha" in attrs else 1.0) - 1.0) > 1e-9:
                return None  # the native elu is alpha 1: another alpha runs on the host, as written
            activations[-1] = ACTIVATION_OPS[node.op_type]
        elif node.op_type == "LeakyRelu" and weights and pending is None and activations[-1] == "identity":
            if abs((attrs["alpha"].f if "alpha" in attrs else 0.01) - 0.01) > 1e-9:
                return None
            activations[-1] = "leaky_relu"
        elif node.op_type == "Softmax" and weights and pending is None:
            if "axis" in attrs and attrs["axis"].i not in (-1, 1):
                return None
            softmax = True
        else:
            return None
        if len(node.output) != 1:
            return None
        current = node.output[0]
    if pending is not None:  # a MatMul without a bias
        weights.append(pending)
        biases.append(np.zeros(pending.shape[1], np.float32))
        activations.append("identity")
    if not weights or current != model.graph.output[0].name:
        return None
    for before, after in zip(weights, weights[1:], strict=False):
        if before.shape[1] != after.shape[0]:
            return None
    return Layers(weights, biases, activations, softmax)


def import_onnx(
    path: str | Path,
    *,
    env: str,
    out: str | Path,
    output: str = "logits",
    log_std: tuple[float, ...] = (),
    deterministic: bool = False,
    assessment_env: str | None = None,
    keep_graph: bool = False,
    overwrite: bool = False,
) -> Any:
    """Bundle the ONNX policy at `path` for `env` (`keep_graph`: run it with onnxruntime even where
    it is a dense chain that could be converted). `output`: what the graph's output is: `logits` or
    `probs` over discrete actions, or `mean`, the action mean of a Gaussian whose state-independent
    `log_std` is given (empty with `deterministic`: act by the mean). Returns the saved bundle."""
    from evagate.bundle import from_params
    from evagate.envs.registry import make_env
    from evagate.nets.onnx_policy import GraphRefused, check_declared_input

    path = Path(path)
    if output not in ("logits", "probs", "mean"):
        raise InputError(f"'{output}' is not logits, probs or mean", field="--output")
    low, high = LOG_STD_RANGE
    if not all(low <= value <= high for value in log_std):  # NaN too
        raise InputError(
            f"must be log standard deviations in [{low:g}, {high:g}], not {list(log_std)}", field="--log-std"
        )
    model, raw = load_checked(path)
    adapter = make_env(env)
    space = adapter.action_space
    continuous = output == "mean"
    if continuous != (space.kind == "continuous"):
        raise InputError(f"--output {output} does not fit {env}'s {space.kind} actions", field="--output")
    actions = int(space.n or 0) if space.kind == "discrete" else int(np.prod(space.shape))
    if continuous and not log_std and not deterministic:
        raise InputError(
            "a Gaussian policy needs --log-std (one value, or one per action), or --deterministic", field="--log-std"
        )
    spread = tuple(log_std) * actions if len(log_std) == 1 else tuple(log_std)
    if continuous and spread and len(spread) != actions:
        raise InputError(f"has {len(spread)} values; {env} has {actions} action dimensions", field="--log-std")
    observation_shape = list(adapter.observation_shape)
    made_by = {"from": "onnx", "file": path.name, "sha256": hashlib.sha256(raw).hexdigest(), "output": output}
    with np.errstate(over="ignore"):  # a float64 weight beyond float32 becomes inf, refused below
        chain = None if keep_graph else dense_chain(model)
    config: dict[str, Any]
    if chain is not None:
        width = int(np.prod(observation_shape))
        if chain.weights[0].shape[0] != width or chain.weights[-1].shape[1] != actions:
            raise InputError(
                f"maps {chain.weights[0].shape[0]} inputs to {chain.weights[-1].shape[1]} outputs; {env} has "
                f"{width} observation values and {actions} actions",
                file=str(path),
            )
        try:  # the chain flattens the observation itself, so a flat input fits as well, batched or not
            check_declared_input(model, [[None, *observation_shape], [None, width], [*observation_shape], [width]])
        except GraphRefused as refused:
            raise InputError(str(refused), file=str(path), field=refused.field) from None
        for index, (w, b) in enumerate(zip(chain.weights, chain.biases, strict=True)):
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise InputError(
                    f"layer {index}'s weights or bias hold NaN or infinite values (as float32)",
                    file=str(path),
                    field="graph.initializer",
                )
        params: dict[str, Any] = {
            "layers": {
                str(i): {"w": w, "b": b} for i, (w, b) in enumerate(zip(chain.weights, chain.biases, strict=True))
            }
        }
        sizes = [int(w.shape[1]) for w in chain.weights]
        if continuous:
            if chain.softmax:
                raise InputError("ends in a Softmax, but --output mean was given", file=str(path), field="--output")
            params["log_std"] = np.asarray(spread or (0.0,) * actions, np.float32)
            kind, config = "layered-gaussian", {"deterministic": deterministic or not spread}
        else:
            graph_output = "logits" if chain.softmax else output  # the Softmax is dropped: the chain gives logits
            if graph_output == "probs":
                check_probabilities(_chain_outputs(chain, probe_observations(observation_shape)), path)
            kind, config = "layered-categorical", {"output": graph_output, "deterministic": deterministic}
        config |= {"observation_shape": observation_shape, "sizes": sizes, "activations": chain.activations}
        made_by["converted"] = "native"
    else:
        params = {"model": np.frombuffer(raw, dtype=np.uint8).copy()}
        config = {
            "observation_shape": observation_shape,
            "actions": actions,
            "model_bytes": len(raw),
            "model_sha256": made_by["sha256"],
        }
        if continuous:
            kind = "onnx-gaussian"
            config |= {"log_std": list(spread), "deterministic": deterministic or not spread}
        else:
            kind = "onnx-categorical"
            config |= {"output": output, "deterministic": deterministic}
        made_by["converted"] = "host (onnxruntime)"
        probe = check_runs(raw, adapter.observation_shape, actions, path, made_by["sha256"])
        if output == "probs":
            check_probabilities(probe, path)
    return from_params(
        kind, config, params, env=env, out=out, assessment_env=assessment_env, made_by=made_by, overwrite=overwrite
    )


def probe_observations(observation_shape) -> np.ndarray:
    """Zero observations and seeded uniform ones in [0, 1) `[10, *obs]` (inside any scaled
    observation's range, as MinAtar's 0/1 planes are): what an import checks outputs on."""
    rng = np.random.default_rng(0)
    uniform = rng.uniform(0.0, 1.0, (8, *observation_shape)).astype(np.float32)
    return np.concatenate([np.zeros((2, *observation_shape), np.float32), uniform])


def _chain_outputs(chain: Layers, obs: np.ndarray) -> np.ndarray:
    """The dense chain's outputs on `obs [B, *obs]` -> `[B, A]`."""
    from evagate.nets.layered import ACTIVATIONS

    values = obs.reshape(obs.shape[0], -1)
    for w, b, activation in zip(chain.weights, chain.biases, chain.activations, strict=True):
        values = np.asarray(ACTIVATIONS[activation](values @ w + b))
    return values


def check_probabilities(outputs: np.ndarray, path: Path) -> None:
    """`--output probs`: every row of the probe's outputs is a distribution (non-negative, sum 1)."""
    if not (np.all(outputs >= 0) and np.all(np.abs(outputs.sum(axis=-1) - 1.0) <= PROBS_TOLERANCE)):
        raise InputError(
            "its outputs are not probabilities (non-negative, summing to 1) on probe observations; "
            "--output logits if they are logits",
            file=str(path),
            field="--output",
        )


def check_runs(raw: bytes, observation_shape: tuple[int, ...], actions: int, path: Path, digest: str) -> np.ndarray:
    """The graph runs on a batch of probe observations and gives `[B, actions]` (onnxruntime),
    finite: -> those outputs."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise InputError(
            "a graph that is not a dense chain runs through onnxruntime: pip install 'evagate[onnx]'"
        ) from None
    from evagate.nets.onnx_policy import GraphRefused, check_graph, check_tensor_sizes, run_graph

    try:
        check_tensor_sizes(check_graph(raw), observation_shape)
    except GraphRefused as refused:
        raise InputError(str(refused), file=str(path), field=refused.field) from None
    try:
        probe = probe_observations(observation_shape)
        out = run_graph(np.frombuffer(raw, np.uint8), probe, observation_shape, actions, digest)
    except Exception as exc:
        raise InputError(
            f"does not map observations {list(observation_shape)} to {actions} outputs: {' '.join(str(exc).split())[:200]}",
            file=str(path),
        ) from None
    if not np.all(np.isfinite(out)):
        raise InputError("gives non-finite outputs on probe observations (zeros and uniform in [0, 1))", file=str(path))
    return out
