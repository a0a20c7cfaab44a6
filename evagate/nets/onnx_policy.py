"""`onnx-categorical` and `onnx-gaussian`: a policy whose network is an ONNX graph that is not a plain MLP, run by onnxruntime on
the host (the `[onnx]` extra).

The graph's bytes are the bundle's one array (`{"model": uint8 [size]}`), hashed like every other
array; the importer has already refused graphs with custom operators, external data or local
functions (`evagate.importing.onnx_graph`), so onnxruntime runs standard operators only. Inside
the jitted assessment the network is a `jax.pure_callback`; sampling stays in JAX, from the
outputs the callback returns, so the same seed gives the same actions. The graph maps a batch of
observations `[N, *obs]` to logits or probabilities `[N, A]`, or to action means `[N, A]`
(`onnx-gaussian`, with a state-independent `log_std` kept in the config).
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.nets.policy import (
    LOG_STD_RANGE,
    ConfigFieldError,
    greedy_probs,
    logits_define_distribution,
    logits_of_probs,
)

MAX_MODEL_BYTES = 256 * 1024 * 1024
# Every tensor the graph computes, per observation: a graph that allocates gigabytes at each step
# (ConstantOfShape of a huge constant shape) is refused before it runs.
MAX_TENSOR_ELEMENTS = 1 << 22
# One observation's pass, every node's output elements and every product's multiply-adds together:
# a Nature-DQN Atari network is about 10 million; a graph of many large nodes would take minutes a step.
MAX_GRAPH_WORK = 1 << 26
MAX_GRAPH_NODES = 10_000


STANDARD_DOMAINS = ("", "ai.onnx")


class GraphRefused(ValueError):
    """An ONNX graph the gate does not run (the message says why; `field` where in the graph)."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


def check_graph(raw: bytes) -> Any:
    """Parse and check ONNX bytes: a valid model of standard operators only, every tensor inside
    the file (no external data), no local functions or subgraphs, one input and one output. Run on import and again
    whenever a bundle is loaded, since a candidate bundle is untrusted whoever made it."""
    try:
        import onnx
    except ImportError:
        raise GraphRefused("ONNX graphs need the onnx extra: pip install 'evagate[onnx]'") from None
    try:
        model = onnx.load_model_from_string(raw)
    except Exception:
        raise GraphRefused("is not an ONNX model") from None
    tensors = list(model.graph.initializer) + [
        attribute.t for node in model.graph.node for attribute in node.attribute if attribute.HasField("t")
    ]
    if any(tensor.data_location == onnx.TensorProto.EXTERNAL for tensor in tensors):
        raise GraphRefused("stores tensors outside the file (external data); embed them")
    if len(model.functions):
        raise GraphRefused("defines local functions; only standard operators are run")
    for node in model.graph.node:
        if node.domain not in STANDARD_DOMAINS or not onnx.defs.has(node.op_type, node.domain or ""):
            raise GraphRefused(
                f"node '{node.name or node.op_type}' uses operator {node.domain + '.' if node.domain else ''}"
                f"{node.op_type}, which is not a standard ONNX operator",
                field="graph.node",
            )
        if any(attribute.HasField("g") or len(attribute.graphs) for attribute in node.attribute):
            raise GraphRefused(f"node '{node.name or node.op_type}' holds a subgraph", field="graph.node")
    try:
        onnx.checker.check_model(model)
    except Exception as exc:
        raise GraphRefused(f"fails the ONNX checker: {' '.join(str(exc).split())[:200]}") from None
    initializers = {tensor.name for tensor in model.graph.initializer}
    if len([i for i in model.graph.input if i.name not in initializers]) != 1:
        raise GraphRefused("must take one input, the observation", field="graph.input")
    if len(model.graph.output) != 1:  # which output acts would be a guess
        raise GraphRefused(f"must give one output, not {len(model.graph.output)}", field="graph.output")
    return model


def check_tensor_sizes(model: Any, observation_shape: tuple[int, ...]) -> None:
    """Shape inference on one observation (`[1, *obs]`, or `[*obs]` for a graph without a batch
    axis) and, for a graph with a batch axis, on two: every tensor a node computes must have a shape
    known before the graph runs, of at most `MAX_TENSOR_ELEMENTS` elements, growing no faster than
    the batch (the gate runs batches of many observations); together with the multiply-adds of its
    products and convolutions, at most `MAX_GRAPH_WORK` per observation, in at most
    `MAX_GRAPH_NODES` nodes. A shape that depends on run-time values cannot be bounded, so such a
    graph is refused (raises `GraphRefused`)."""
    if len(model.graph.node) > MAX_GRAPH_NODES:
        raise GraphRefused(f"has {len(model.graph.node):,} nodes (at most {MAX_GRAPH_NODES:,})", field="graph.node")
    check_declared_input(model, [[None, *observation_shape], list(observation_shape)])
    dims = _feed(model).type.tensor_type.shape.dim
    batched = len(dims) == len(observation_shape) + 1
    if len(dims) != len(observation_shape) + int(batched):  # no declared shape: shape inference needs one
        raise GraphRefused(
            f"takes a rank-{len(dims)} input; observations {list(observation_shape)} need rank "
            f"{len(observation_shape)} or {len(observation_shape) + 1}",
            field="graph.input",
        )
    one = _inferred_shapes(model, [1, *observation_shape] if batched else list(observation_shape))
    two = one
    if batched and not (dims[0].HasField("dim_value") and dims[0].dim_value == 1):  # a fixed batch of 1 runs row by row
        two = _inferred_shapes(model, [2, *observation_shape])
    work = 0
    for node in model.graph.node:
        label = node.name or node.op_type
        for name in node.output:
            sizes, doubled = one.get(name), two.get(name)
            if sizes is None or doubled is None:
                raise GraphRefused(
                    f"node '{label}' computes '{name[:64]}' of a shape known only at run time, which the gate cannot bound",
                    field="graph.node",
                )
            elements, elements_for_two = math.prod(sizes), math.prod(doubled)
            if elements > MAX_TENSOR_ELEMENTS:
                raise GraphRefused(
                    f"node '{label}' computes '{name[:64]}' of {elements:,} elements per "
                    f"observation (at most {MAX_TENSOR_ELEMENTS:,})",
                    field="graph.node",
                )
            if elements_for_two > 2 * elements:
                raise GraphRefused(
                    f"node '{label}' computes '{name[:64]}' of {elements:,} elements for one observation and "
                    f"{elements_for_two:,} for two: it grows faster than the batch",
                    field="graph.node",
                )
            work += elements
        work += _multiply_adds(node, one)
        if work > MAX_GRAPH_WORK:
            raise GraphRefused(
                f"computes more than {MAX_GRAPH_WORK:,} elements and multiply-adds per observation (at node '{label}')",
                field="graph.node",
            )


def _feed(model: Any) -> Any:
    """The graph's one input that is not an initializer (`check_graph` made sure there is one)."""
    initializers = {tensor.name for tensor in model.graph.initializer}
    (feed,) = [i for i in model.graph.input if i.name not in initializers]
    return feed


def check_declared_input(model: Any, layouts: list[list[int | None]]) -> None:
    """The input shape the graph declares is one of `layouts` (None: a free dimension, the batch;
    a dimension the graph leaves unnamed is free too). Raises `GraphRefused` otherwise: a
    channels-first network fed channels-last observations would compute another policy without
    any error."""
    tensor_type = _feed(model).type.tensor_type
    if not tensor_type.HasField("shape"):
        return  # no declared shape: the observation is fed as the documented layout
    dims = [d.dim_value if d.HasField("dim_value") else None for d in tensor_type.shape.dim]
    for shape in layouts:
        if len(dims) == len(shape) and all(
            d in (None, 0) or s is None or d == s for d, s in zip(dims, shape, strict=True)
        ):
            return
    shown = ", ".join(str(d.dim_value or d.dim_param or "?") for d in tensor_type.shape.dim)
    written = ["[" + ", ".join("N" if s is None else str(s) for s in shape) + "]" for shape in layouts]
    message = f"takes input [{shown}]; the environment's observations are fed as {' or '.join(dict.fromkeys(written))}"
    if any(sorted(dims[1:], key=str) == sorted(shape[1:], key=str) for shape in layouts if len(shape) == len(dims)):
        message += (
            " (the same axes in another order: a channels-first network needs a Transpose in front of its first layer)"
        )
    raise GraphRefused(message, field="graph.input")


def _inferred_shapes(model: Any, input_shape: list[int]) -> dict[str, list[int]]:
    """Every tensor's shape with the graph's input fixed to `input_shape` (fully known shapes
    only; a tensor with an unknown dimension is left out)."""
    import onnx

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    dims = _feed(probe).type.tensor_type.shape.dim
    for dim, size in zip(dims, input_shape, strict=True):
        if dim.HasField("dim_value") and dim.dim_value not in (size, 0):  # a batch fixed at another size
            raise GraphRefused(f"takes a batch of {dim.dim_value} observations, not {size}", field="graph.input")
        dim.dim_value = size
    try:
        inferred = onnx.shape_inference.infer_shapes(probe, strict_mode=True, data_prop=True)
    except Exception as exc:
        raise GraphRefused(f"fails shape inference: {' '.join(str(exc).split())[:200]}") from None
    shapes = {tensor.name: [int(n) for n in tensor.dims] for tensor in inferred.graph.initializer}
    for value in [*inferred.graph.input, *inferred.graph.value_info, *inferred.graph.output]:
        if value.type.HasField("tensor_type") and value.type.tensor_type.HasField("shape"):
            dims = value.type.tensor_type.shape.dim
            if all(d.HasField("dim_value") for d in dims):
                shapes[value.name] = [int(d.dim_value) for d in dims]
    return shapes


def _multiply_adds(node: Any, shapes: dict[str, list[int]]) -> int:
    """The multiply-adds of a matrix product or convolution node (0 for other nodes): their work
    is not bounded by the sizes of the tensors they compute."""
    output = shapes.get(node.output[0], []) if node.output else []
    inputs = [shapes.get(name, []) for name in node.input]
    if node.op_type in ("MatMul", "MatMulInteger", "Gemm") and inputs and inputs[0]:
        transposed = node.op_type == "Gemm" and any(a.name == "transA" and a.i for a in node.attribute)
        inner = inputs[0][-2] if transposed and len(inputs[0]) >= 2 else inputs[0][-1]
        return math.prod(output) * inner
    if node.op_type in ("Conv", "ConvInteger", "ConvTranspose") and len(inputs) > 1 and inputs[1]:
        return math.prod(output) * math.prod(inputs[1][1:])
    return 0


_SESSIONS: dict[str, Any] = {}  # onnxruntime sessions by their graph's SHA-256


def _session(model: np.ndarray, digest: str) -> Any:
    """The graph's session, made once per graph: later calls find it by `digest` without reading
    the bytes again (the callback runs at every environment step)."""
    session = _SESSIONS.get(digest)
    if session is None:
        import onnxruntime

        raw = np.asarray(model, dtype=np.uint8).reshape(-1).tobytes()
        if hashlib.sha256(raw).hexdigest() != digest:
            raise ValueError("the graph's bytes do not have the SHA-256 its policy's config names")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1  # many tiny batches: threads cost more than they give
        options.log_severity_level = 3
        session = _SESSIONS[digest] = onnxruntime.InferenceSession(raw, options, providers=["CPUExecutionProvider"])
    return session


def run_graph(
    model: np.ndarray, obs: np.ndarray, observation_shape: tuple[int, ...], width: int, digest: str
) -> np.ndarray:
    """The graph's first output on observations `[..., *obs]` -> `[..., width]` (float32). A graph
    whose input has a fixed batch of 1 is run one observation at a time."""
    session = _session(model, digest)
    lead = obs.shape[: obs.ndim - len(observation_shape)]
    batch = np.asarray(obs, dtype=np.float32).reshape((-1, *observation_shape))
    feed = session.get_inputs()[0]
    if feed.shape and feed.shape[0] == 1 and batch.shape[0] != 1:
        out = np.concatenate([session.run(None, {feed.name: row[None]})[0] for row in batch])
    else:
        out = session.run(None, {feed.name: batch})[0]
    return np.asarray(out, dtype=np.float32).reshape((*lead, width))


@dataclass(frozen=True)
class _OnnxNetwork:
    observation_shape: tuple[int, ...]
    actions: int  # discrete actions, or the action dimension
    model_bytes: int  # the graph's size: the layout of its one array
    model_sha256: str  # the graph's SHA-256, checked on load: it names the graph's session

    def __post_init__(self):
        object.__setattr__(self, "observation_shape", tuple(self.observation_shape))
        if not (0 < self.model_bytes <= MAX_MODEL_BYTES) or not (0 < self.actions <= 65_536):
            raise ValueError("model size or action count out of range")

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {"model": jnp.zeros(self.model_bytes, jnp.uint8)}

    def check_params(self, params: dict[str, Any]) -> None:
        """The graph in `params` passes `check_graph` (raises `GraphRefused`): a bundle's arrays are
        checked when it is loaded, before onnxruntime ever sees them."""
        raw = np.asarray(params["model"], dtype=np.uint8).tobytes()
        if hashlib.sha256(raw).hexdigest() != self.model_sha256:
            raise GraphRefused("the graph's bytes do not have the SHA-256 the config names (model_sha256)")
        check_tensor_sizes(check_graph(raw), self.observation_shape)

    def outputs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        """The graph on one observation `[*obs]` (or a batch), through a host callback -> `[..., A]`."""
        model = params["model"]
        if model.shape != (self.model_bytes,):
            raise ValueError(f"model array {model.shape}, config says {self.model_bytes} bytes")
        lead = obs.shape[: obs.ndim - len(self.observation_shape)]
        shape = jax.ShapeDtypeStruct((*lead, self.actions), jnp.float32)
        host = functools.partial(
            run_graph, observation_shape=self.observation_shape, width=self.actions, digest=self.model_sha256
        )
        return jax.pure_callback(host, shape, model, obs.astype(jnp.float32), vmap_method="expand_dims")


@dataclass(frozen=True)
class OnnxCategoricalPolicy(_OnnxNetwork):
    output: str = "logits"  # or probs
    deterministic: bool = False
    kind: str = "onnx-categorical"

    def __post_init__(self):
        super().__post_init__()
        if self.output not in ("logits", "probs"):
            raise ValueError(f"output must be logits or probs, not {self.output!r}")

    def config(self) -> dict[str, Any]:
        return {
            "observation_shape": list(self.observation_shape),
            "actions": self.actions,
            "model_bytes": self.model_bytes,
            "model_sha256": self.model_sha256,
            "output": self.output,
            "deterministic": self.deterministic,
        }

    def _logits(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        out = self.outputs(params, obs)
        return logits_of_probs(out) if self.output == "probs" else out

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        logits = self._logits(params, obs)
        return greedy_probs(logits) if self.deterministic else jax.nn.softmax(logits)

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return self.defined_action(params, obs, key)[0]

    def defined_action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The action and whether its distribution was defined, from one call of the graph
        (`evagate.nets.kinds.defined_action`)."""
        logits = self._logits(params, obs)
        action = jnp.argmax(logits) if self.deterministic else jax.random.categorical(key, logits)
        return action, logits_define_distribution(logits)


@dataclass(frozen=True)
class OnnxGaussianPolicy(_OnnxNetwork):
    log_std: tuple[float, ...] = ()  # the Gaussian's state-independent log std; empty: deterministic
    deterministic: bool = False
    kind: str = "onnx-gaussian"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "log_std", tuple(self.log_std))
        if len(self.log_std) not in (0, self.actions):
            raise ValueError(f"log_std has {len(self.log_std)} values for {self.actions} action dimensions")
        low, high = LOG_STD_RANGE
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in self.log_std)
        if not (numbers and all(low <= v <= high for v in self.log_std)):  # also refuses NaN and "nan"
            raise ConfigFieldError(
                "log_std", f"must be numbers in [{low:g}, {high:g}], as evagate import onnx --log-std gives"
            )
        object.__setattr__(self, "log_std", tuple(float(v) for v in self.log_std))

    def config(self) -> dict[str, Any]:
        return {
            "observation_shape": list(self.observation_shape),
            "actions": self.actions,
            "model_bytes": self.model_bytes,
            "model_sha256": self.model_sha256,
            "log_std": list(self.log_std),
            "deterministic": self.deterministic,
        }

    def _spread(self) -> jax.Array | None:
        return None if self.deterministic or not self.log_std else jnp.exp(jnp.asarray(self.log_std))

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return self.defined_action(params, obs, key)[0]

    def defined_action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The action and whether it was finite (so was its mean: the spread is bounded, `LOG_STD_RANGE`),
        from one call of the graph."""
        mean, spread = self.outputs(params, obs), self._spread()
        action = mean if spread is None else mean + spread * jax.random.normal(key, mean.shape)
        return action, jnp.all(jnp.isfinite(action))

    def action_moments(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, spread = self.outputs(params, obs), self._spread()
        return mean, jnp.zeros_like(mean) if spread is None else jnp.broadcast_to(spread, mean.shape)
