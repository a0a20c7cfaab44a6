"""Policy kinds as init/apply pairs in small frozen structs (Brax's habit).

Each kind is rebuilt from `kind` + `config` alone (the bundle's JSON metadata), so loading a
checkpoint never executes code it reads.

- `tabular`: a deterministic action table indexed by a gridworld observation
  `[grid_id, row, col]` (appendix G.1's five policies).
- `uniform-random`: no parameters; rolled out by `suite sample` without a base bundle.
- `categorical-mlp`: PureJaxRL's MinAtar actor-critic (separate actor and critic MLPs, ReLU,
  orthogonal init); the policy samples from the actor's logits, the critic is A2C's baseline.
- `gaussian-mlp`: PureJaxRL's continuous actor-critic, in `evagate.nets.gaussian`.
- `*-mix`: a trained kind mixed with the uniform policy and pulled towards one action (a
  reference zoo's perturbed members).

`evagate.nets.kinds` maps each kind's name to its class (`policy_from_config`).

The trainer sees the two actor-critic kinds through one interface: `sample` (action and value),
`evaluate` (log-probability, entropy and value of given actions), `value`, and `observe` (update
the normalizer with a batch of observations; the identity for kinds without one).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal


class Policy(Protocol):
    @property
    def kind(self) -> str: ...

    def __hash__(self) -> int: ...  # compiled rollouts are cached per policy

    def config(self) -> dict[str, Any]:
        """JSON-serialisable configuration from which `policy_from_config` rebuilds it."""

    def init(self, key: jax.Array) -> dict[str, Any]:
        """Fresh parameters."""

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        """An action for one observation `[*obs_shape]` (sampled for stochastic kinds)."""


class DiscretePolicy(Policy, Protocol):
    """A policy over discrete actions that exposes its action distribution."""

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        """pi(. | s) for one observation `[*obs_shape]` -> `[A]` (what OPE reweights by)."""


def config_of(policy: Any) -> dict[str, Any]:
    config = asdict(policy)
    config.pop("kind")
    if config.get("weights_in_params") is False:  # only a kernel form names it; bundles never do
        config.pop("weights_in_params")
    return config


class ConfigFieldError(ValueError):
    """A built-in kind's config field holds a value of another type or range than the kind allows."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(message)
        self.name = name


# The log standard deviations a Gaussian kind whose spread is config (not a trained parameter) may
# have: exp(20) is already 4.9e8; beyond it the actions are noise, or the standard deviation is 0 or inf.
LOG_STD_RANGE = (-20.0, 20.0)
# How far from 1 a network's probabilities output may sum (float32 softmax rounding is ~1e-6).
PROBS_TOLERANCE = 1e-3


def logits_of_probs(probs: jax.Array) -> jax.Array:
    """Logits `[..., A]` of a network's probabilities output `[..., A]`: log p, and NaN wherever the
    output is no distribution (an entry negative or not finite, or a sum off 1 by more than
    `PROBS_TOLERANCE`), so an action drawn from it counts as undefined rather than uniform."""
    valid = (
        jnp.all(jnp.isfinite(probs), axis=-1, keepdims=True)
        & jnp.all(probs >= 0, axis=-1, keepdims=True)
        & (jnp.abs(jnp.sum(probs, axis=-1, keepdims=True) - 1.0) <= PROBS_TOLERANCE)
    )
    return jnp.where(valid, jnp.log(jnp.clip(probs, 1e-30, None)), jnp.nan)


def logits_define_distribution(logits: jax.Array) -> jax.Array:
    """Whether `logits [A]` define a distribution (a bool `[]`): none is NaN or +inf, and not all
    are -inf. A -inf logit alone masks an action."""
    return jnp.all(jnp.isfinite(jax.nn.softmax(logits)))


def greedy_probs(logits: jax.Array) -> jax.Array:
    """A deterministic policy's distribution `[A]`: one-hot at the argmax of `logits [A]`, and NaN
    wherever the logits define no distribution, as a softmax of them would be: argmax picks an
    action from NaN logits too, and the gate must see that it was not chosen."""
    defined = logits_define_distribution(logits)
    return jnp.where(defined, jax.nn.one_hot(jnp.argmax(logits), logits.shape[-1]), jnp.nan)


MIXTURE = "mixture"  # a compiled kernel's parameters: the mixing weights of a `*-mix` kind


def mixture_parts(policy: Any, params: dict[str, Any]) -> tuple[dict[str, Any], Any, Any, Any]:
    """A `*-mix` policy's (base parameters, epsilon, favour, favoured action): its own fields, or
    in its kernel form the traced weights in `params`."""
    if not policy.weights_in_params:
        return params, policy.epsilon, policy.favour, policy.favoured_action
    weights = params[MIXTURE]
    return params["policy"], weights["epsilon"], weights["favour"], weights["favoured_action"]


def shared_kernel_form(policy: Any, params: Any) -> tuple[Any, Any]:
    """(policy, params) as a compiled rollout takes them. A mixture's weights move from the policy,
    which keys the compiled program, into its parameters, which are traced, so every mixture of a
    base (a zoo's epsilon and favour copies, whatever their values) runs one program. Other kinds
    come back as they are."""
    move = getattr(policy, "with_weights_in_params", None)
    return move(params) if move is not None else (policy, params)


@dataclass(frozen=True)
class TabularPolicy:
    """`table[grid_id, row, col]` is the action taken in that cell. Deterministic."""

    num_grids: int
    rows: int
    cols: int
    num_actions: int
    kind: str = "tabular"

    def config(self) -> dict[str, Any]:
        return config_of(self)

    def init(self, key: jax.Array) -> dict[str, jax.Array]:
        table = jax.random.randint(key, (self.num_grids, self.rows, self.cols), 0, self.num_actions)
        return {"table": table.astype(jnp.int32)}

    def action(self, params: dict[str, jax.Array], obs: jax.Array, key: jax.Array) -> jax.Array:
        grid, row, col = (obs.astype(jnp.int32)[i] for i in range(3))
        return params["table"][grid, row, col]

    def action_probs(self, params: dict[str, jax.Array], obs: jax.Array) -> jax.Array:
        return jax.nn.one_hot(self.action(params, obs, jax.random.PRNGKey(0)), self.num_actions)

    def invalid_actions(self, params: dict[str, Any], num_actions: int) -> str | None:
        """What is wrong with the table's actions for an environment of `num_actions`, or None."""
        table = np.asarray(params["table"])
        low, high = (int(table.min()), int(table.max())) if table.size else (0, 0)
        if low < 0 or high >= min(num_actions, self.num_actions):
            return f"its action table holds actions from {low} to {high}"
        return None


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
            dense: dict[str, Any] = dict(kernel_init=orthogonal(np.sqrt(2)), bias_init=constant(0.0))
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
        config = config_of(self)
        config["observation_shape"] = list(self.observation_shape)
        return config

    def init(self, key: jax.Array) -> dict[str, Any]:
        variables = self.network.init(key, jnp.zeros(self.observation_shape))
        return cast(dict[str, Any], variables)  # flax returns a plain dict

    def logits_and_value(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs `[..., *obs_shape]` -> logits `[..., A]`, value `[...]`."""
        return cast(tuple[jax.Array, jax.Array], self.network.apply(params, obs))

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        logits, _ = self.logits_and_value(params, obs)
        return jax.random.categorical(key, logits)

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return jax.nn.softmax(self.logits_and_value(params, obs)[0])

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs `[..., *obs_shape]` -> (actions `[...]`, values `[...]`)."""
        logits, value = self.logits_and_value(params, obs)
        return jax.random.categorical(key, logits), value

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs `[..., *obs_shape]`, actions `[...]` -> (log pi(a|s), entropy, value), each `[...]`."""
        logits, value = self.logits_and_value(params, obs)
        log_probs = jax.nn.log_softmax(logits)
        chosen = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
        entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)
        return chosen, entropy, value

    def value(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return self.logits_and_value(params, obs)[1]

    def observe(self, params: dict[str, Any], obs: jax.Array) -> dict[str, Any]:
        return params


@dataclass(frozen=True)
class MixedCategoricalPolicy(CategoricalMLPPolicy):
    """A categorical MLP policy mixed with the uniform policy (epsilon) and with one favoured
    action (favour): pi = (1 - epsilon - favour) softmax(logits) + epsilon / A + favour onehot(a*).
    The degraded candidates a reference population holds (`evagate.population.zoo`); same parameters as its base.

    `weights_in_params` marks the form a compiled kernel holds (`shared_kernel_form`): the weights
    are read from the parameters, so the mixtures of one base share one program."""

    epsilon: float = 0.0
    favoured_action: int = 0
    favour: float = 0.0
    kind: str = "categorical-mlp-mix"
    weights_in_params: bool = False

    def __post_init__(self):
        super().__post_init__()
        if not (0.0 <= self.epsilon and 0.0 <= self.favour and self.epsilon + self.favour <= 1.0):
            raise TypeError("epsilon and favour must be >= 0 with a sum <= 1")
        if not 0 <= self.favoured_action < self.num_actions:
            raise TypeError("favoured_action must be an action")

    def with_weights_in_params(self, params: dict[str, Any]) -> tuple[MixedCategoricalPolicy, dict[str, Any]]:
        weights = {
            "epsilon": jnp.float32(self.epsilon),
            "favour": jnp.float32(self.favour),
            "favoured_action": jnp.int32(self.favoured_action),
        }
        shared = replace(self, epsilon=0.0, favour=0.0, favoured_action=0, weights_in_params=True)
        return shared, {"policy": params, MIXTURE: weights}

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        base, epsilon, favour, favoured_action = mixture_parts(self, params)
        learnt = jax.nn.softmax(self.logits_and_value(base, obs)[0])
        favoured = jax.nn.one_hot(favoured_action, self.num_actions)
        return (1.0 - epsilon - favour) * learnt + epsilon / self.num_actions + favour * favoured

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.categorical(key, jnp.log(self.action_probs(params, obs)))

    def value(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return super().value(mixture_parts(self, params)[0], obs)

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.action(params, obs, key), self.value(params, obs)

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        log_probs = jnp.log(self.action_probs(params, obs))
        chosen = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
        entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)
        return chosen, entropy, self.value(params, obs)


@dataclass(frozen=True)
class UniformRandomPolicy:
    """Uniform over `num_actions`, no parameters: the base policy of a bootstrap suite (start
    states visited before any policy was trained), and the floor a gate must refuse."""

    num_actions: int
    kind: str = "uniform-random"

    def config(self) -> dict[str, Any]:
        return config_of(self)

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {}

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.num_actions)

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return jnp.full((self.num_actions,), 1.0 / self.num_actions)


@dataclass(frozen=True)
class UniformBoxPolicy:
    """Uniform over the control range [-1, 1]^action_dim: the continuous bootstrap base policy."""

    action_dim: int
    kind: str = "uniform-box"

    def config(self) -> dict[str, Any]:
        return config_of(self)

    def init(self, key: jax.Array) -> dict[str, Any]:
        return {}

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (self.action_dim,), minval=-1.0, maxval=1.0)


def uniform_policy_for(action_space: Any) -> UniformRandomPolicy | UniformBoxPolicy:
    """The parameter-free random policy of an action space (a bootstrap suite's base)."""
    if action_space.kind == "discrete":
        return UniformRandomPolicy(action_space.n)
    (action_dim,) = action_space.shape
    return UniformBoxPolicy(action_dim)
