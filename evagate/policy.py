"""Policy kinds as init/apply pairs in small frozen structs (Brax's habit).

Each kind is rebuilt from `kind` + `config` alone (the bundle's JSON metadata), so loading a
checkpoint never executes code it reads.

- `tabular`: a deterministic action table indexed by a gridworld observation
  `[grid_id, row, col]` (appendix G.1's five policies).
- `uniform-random`: no parameters; rolled out by `suite sample` without a base bundle.
- `categorical-mlp`: PureJaxRL's MinAtar actor-critic (separate actor and critic MLPs, ReLU,
  orthogonal init); the policy samples from the actor's logits, the critic is A2C's baseline.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal


class Policy(Protocol):
    kind: str

    def config(self) -> dict[str, Any]:
        """JSON-serialisable configuration from which `policy_from_config` rebuilds it."""

    def init(self, key: jax.Array) -> dict[str, Any]:
        """Fresh parameters."""

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        """An action for one observation `[*obs_shape]` (sampled for stochastic kinds)."""

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        """pi(. | s) for one observation `[*obs_shape]` -> `[A]` (what OPE reweights by)."""


def _config_of(policy: Any) -> dict[str, Any]:
    config = asdict(policy)
    config.pop("kind")
    return config


@dataclass(frozen=True)
class TabularPolicy:
    """`table[grid_id, row, col]` is the action taken in that cell. Deterministic."""

    num_grids: int
    rows: int
    cols: int
    num_actions: int
    kind: str = "tabular"

    def config(self) -> dict[str, Any]:
        return _config_of(self)

    def init(self, key: jax.Array) -> dict[str, jax.Array]:
        table = jax.random.randint(key, (self.num_grids, self.rows, self.cols), 0, self.num_actions)
        return {"table": table.astype(jnp.int32)}

    def action(self, params: dict[str, jax.Array], obs: jax.Array, key: jax.Array) -> jax.Array:
        grid, row, col = (obs.astype(jnp.int32)[i] for i in range(3))
        return params["table"][grid, row, col]

    def action_probs(self, params: dict[str, jax.Array], obs: jax.Array) -> jax.Array:
        return jax.nn.one_hot(self.action(params, obs, jax.random.PRNGKey(0)), self.num_actions)


class ActorCriticMLP(nn.Module):
    """Separate actor and critic MLPs on the flattened observation `[..., obs] -> ([..., A], [...])`."""

    num_actions: int
    hidden: int
    layers: int
    obs_rank: int  # trailing axes of one observation, flattened first

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        batch_shape = obs.shape[: obs.ndim - self.obs_rank]
        x = obs.reshape((*batch_shape, -1)).astype(jnp.float32)
        actor, critic = x, x
        for _ in range(self.layers):
            dense = dict(kernel_init=orthogonal(np.sqrt(2)), bias_init=constant(0.0))
            actor = nn.relu(nn.Dense(self.hidden, **dense)(actor))
            critic = nn.relu(nn.Dense(self.hidden, **dense)(critic))
        logits = nn.Dense(self.num_actions, kernel_init=orthogonal(0.01), bias_init=constant(0.0))(actor)
        value = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=constant(0.0))(critic)
        return logits, jnp.squeeze(value, -1)


@dataclass(frozen=True)
class CategoricalMLPPolicy:
    """A stochastic policy over `num_actions` with a critic head, for A2C on MinAtar."""

    observation_shape: tuple[int, ...]
    num_actions: int
    hidden: int = 64
    layers: int = 2
    kind: str = "categorical-mlp"

    def __post_init__(self):
        object.__setattr__(self, "observation_shape", tuple(self.observation_shape))  # JSON gives lists

    @property
    def network(self) -> ActorCriticMLP:
        return ActorCriticMLP(self.num_actions, self.hidden, self.layers, len(self.observation_shape))

    def config(self) -> dict[str, Any]:
        config = _config_of(self)
        config["observation_shape"] = list(self.observation_shape)
        return config

    def init(self, key: jax.Array) -> dict[str, Any]:
        return self.network.init(key, jnp.zeros(self.observation_shape))

    def logits_and_value(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs `[..., *obs_shape]` -> logits `[..., A]`, value `[...]`."""
        return self.network.apply(params, obs)

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        logits, _ = self.logits_and_value(params, obs)
        return jax.random.categorical(key, logits)

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return jax.nn.softmax(self.logits_and_value(params, obs)[0])


@dataclass(frozen=True)
class UniformRandomPolicy:
    """Uniform over `num_actions`, no parameters: the base policy of a bootstrap suite (start
    states visited before any policy was trained). Never saved, so not in POLICY_KINDS."""

    num_actions: int
    kind: str = "uniform-random"

    def config(self) -> dict[str, Any]:
        return _config_of(self)

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {}

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.num_actions)

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return jnp.full((self.num_actions,), 1.0 / self.num_actions)


POLICY_KINDS = {"tabular": TabularPolicy, "categorical-mlp": CategoricalMLPPolicy}


def policy_from_config(kind: str, config: dict[str, Any]) -> Policy:
    """Rebuild a policy from its metadata. Raises KeyError / TypeError on an unknown kind or config."""
    return POLICY_KINDS[kind](**config)
