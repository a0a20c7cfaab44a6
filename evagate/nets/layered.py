"""Policies described layer by layer: the kinds an imported network becomes (`evagate import`).

A chain of dense layers `x <- act_i(x W_i + b_i)` on the flattened observation, each layer's size
and activation in the config, so a network trained elsewhere (PyTorch, Stable-Baselines3, an ONNX
export) runs as a native, jittable kind inside the jitted assessment:

- `layered-categorical`: the last layer's outputs are logits (or probabilities, `output: probs`)
  over the discrete actions;
- `layered-gaussian`: the last layer's outputs are the action mean; a state-independent
  `log_std [A]` parameter gives the diagonal Gaussian's spread (Stable-Baselines3's and
  PureJaxRL's parameterisation). Actions are unbounded samples; the environment clips them.

`deterministic: true` acts by the mode instead (argmax, the mean), as Stable-Baselines3's
`predict(deterministic=True)`. Parameters: `{"layers": {"0": {"w": [in, out], "b": [out]}, ...},
"log_std": [A]}` (w in the `x @ w` orientation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.nets.policy import greedy_probs, logits_of_probs

ACTIVATIONS = {
    "identity": lambda x: x,
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "sigmoid": jax.nn.sigmoid,
    "elu": jax.nn.elu,
    "leaky_relu": lambda x: jax.nn.leaky_relu(x, 0.01),  # torch's and ONNX's default slope
    "softplus": jax.nn.softplus,
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
}
OUTPUTS = ("logits", "probs")
MAX_LAYERS, MAX_WIDTH = 64, 65_536  # what a config may claim


def _check_layers(observation_shape: tuple[int, ...], sizes: tuple[int, ...], activations: tuple[str, ...]) -> None:
    if not sizes or len(sizes) > MAX_LAYERS or len(activations) != len(sizes):
        raise ValueError(f"{len(sizes)} layer sizes and {len(activations)} activations (1 to {MAX_LAYERS}, one each)")
    if any(not (0 < int(size) <= MAX_WIDTH) for size in sizes) or not observation_shape:
        raise ValueError(f"layer sizes must be 1 to {MAX_WIDTH}")
    unknown = sorted(set(activations) - set(ACTIVATIONS))
    if unknown:
        raise ValueError(f"unknown activations {unknown} (known: {sorted(ACTIVATIONS)})")


def _init_layers(observation_shape: tuple[int, ...], sizes: tuple[int, ...], key: jax.Array) -> dict[str, Any]:
    width = int(np.prod(observation_shape))
    layers = {}
    for index, (size, layer_key) in enumerate(zip(sizes, jax.random.split(key, len(sizes)), strict=True)):
        scale = 1.0 / np.sqrt(width)
        layers[str(index)] = {
            "w": jax.random.uniform(layer_key, (width, size), minval=-scale, maxval=scale),
            "b": jnp.zeros(size),
        }
        width = size
    return layers


def forward(params: dict[str, Any], activations: tuple[str, ...], obs: jax.Array) -> jax.Array:
    """The chain of layers on one flattened observation `obs [*obs]` -> `[sizes[-1]]`."""
    x = obs.reshape(-1).astype(jnp.float32)
    for index, name in enumerate(activations):
        layer = params["layers"][str(index)]
        expected = (x.shape[0], layer["b"].shape[0])
        if layer["w"].shape != expected:
            raise ValueError(f"layer {index}: weights {layer['w'].shape}, input {x.shape[0]} wide")
        x = ACTIVATIONS[name](x @ layer["w"] + layer["b"])
    return x


@dataclass(frozen=True)
class _Layered:
    observation_shape: tuple[int, ...]
    sizes: tuple[int, ...]  # each layer's output width; the last is the actions (or their dimension)
    activations: tuple[str, ...]  # after each layer; the last one is usually identity

    def __post_init__(self):
        for name in ("observation_shape", "sizes", "activations"):
            object.__setattr__(self, name, tuple(getattr(self, name)))  # JSON gives lists
        _check_layers(self.observation_shape, self.sizes, self.activations)

    def config(self) -> dict[str, Any]:
        config = {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}
        config.pop("kind")
        return config


@dataclass(frozen=True)
class LayeredCategoricalPolicy(_Layered):
    output: str = "logits"  # or probs: the last layer already gives probabilities
    deterministic: bool = False
    kind: str = "layered-categorical"

    def __post_init__(self):
        super().__post_init__()
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, not {self.output!r}")

    @property
    def num_actions(self) -> int:
        return int(self.sizes[-1])

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {"layers": _init_layers(self.observation_shape, self.sizes, key)}

    def logits(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        out = forward(params, self.activations, obs)
        return logits_of_probs(out) if self.output == "probs" else out

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        logits = self.logits(params, obs)
        return greedy_probs(logits) if self.deterministic else jax.nn.softmax(logits)

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        logits = self.logits(params, obs)
        return jnp.argmax(logits) if self.deterministic else jax.random.categorical(key, logits)


@dataclass(frozen=True)
class LayeredGaussianPolicy(_Layered):
    deterministic: bool = False
    kind: str = "layered-gaussian"

    @property
    def action_dim(self) -> int:
        return int(self.sizes[-1])

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {"layers": _init_layers(self.observation_shape, self.sizes, key), "log_std": jnp.zeros(self.action_dim)}

    def _mean(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        if params["log_std"].shape != (self.action_dim,):
            raise ValueError(f"log_std {params['log_std'].shape}, actions {self.action_dim}")
        return forward(params, self.activations, obs)

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        mean = self._mean(params, obs)
        if self.deterministic:
            return mean
        return mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)

    def action_moments(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs `[k, *obs]` -> per-dimension action mean and standard deviation, `[k, A]` each."""
        mean = jax.vmap(lambda o: self._mean(params, o))(obs)
        std = jnp.zeros_like(mean) if self.deterministic else jnp.broadcast_to(jnp.exp(params["log_std"]), mean.shape)
        return mean, std

    def log_prob(self, params: dict[str, Any], obs: jax.Array, actions: jax.Array) -> jax.Array:
        """log pi(a|s) `[...]` of a stochastic policy (OPE reweights by it)."""
        from evagate.nets.gaussian import gaussian_log_prob

        flat = obs.reshape(*obs.shape[: obs.ndim - len(self.observation_shape)], -1)
        mean = jnp.vectorize(lambda o: self._mean(params, o), signature="(d)->(a)")(flat)
        return gaussian_log_prob(mean, params["log_std"], actions)
