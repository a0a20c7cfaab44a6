"""Policy kinds as init/apply pairs in small frozen structs (Brax's habit).

Each kind is rebuilt from `kind` + `config` alone (the bundle's JSON metadata), so loading a
checkpoint never executes code it reads.

- `tabular`: a deterministic action table indexed by a gridworld observation
  `[grid_id, row, col]` (appendix G.1's five policies).
- `uniform-random`: no parameters; rolled out by `suite sample` without a base bundle.
- `categorical-mlp`: PureJaxRL's MinAtar actor-critic (separate actor and critic MLPs, ReLU,
  orthogonal init); the policy samples from the actor's logits, the critic is A2C's baseline.
- `gaussian-mlp`: PureJaxRL's continuous actor-critic (2x256 tanh, a state-independent log-std)
  behind a running observation normalizer whose statistics are part of the parameters, so a
  bundle acts exactly as it did in training.

The trainer sees the two actor-critic kinds through one interface: `sample` (action and value),
`evaluate` (log-probability, entropy and value of given actions), `value`, and `observe` (update
the normalizer with a batch of observations; the identity for kinds without one).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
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
        config = _config_of(self)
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
    The degraded candidates a reference population holds (`evagate.population.zoo`); same parameters as its base."""

    epsilon: float = 0.0
    favoured_action: int = 0
    favour: float = 0.0
    kind: str = "categorical-mlp-mix"

    def __post_init__(self):
        super().__post_init__()
        if not (0.0 <= self.epsilon and 0.0 <= self.favour and self.epsilon + self.favour <= 1.0):
            raise TypeError("epsilon and favour must be >= 0 with a sum <= 1")
        if not 0 <= self.favoured_action < self.num_actions:
            raise TypeError("favoured_action must be an action")

    def action_probs(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        learnt = jax.nn.softmax(self.logits_and_value(params, obs)[0])
        favoured = jax.nn.one_hot(self.favoured_action, self.num_actions)
        return (1.0 - self.epsilon - self.favour) * learnt + self.epsilon / self.num_actions + self.favour * favoured

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.categorical(key, jnp.log(self.action_probs(params, obs)))

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.action(params, obs, key), self.value(params, obs)

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        log_probs = jnp.log(self.action_probs(params, obs))
        chosen = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
        entropy = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)
        return chosen, entropy, self.value(params, obs)


class GaussianActorCritic(nn.Module):
    """PureJaxRL's continuous actor-critic: obs `[..., D]` -> (mean `[..., A]`, log_std `[A]`, value `[...]`)."""

    action_dim: int
    hidden: int
    layers: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        actor, critic = obs, obs
        for _ in range(self.layers):
            dense: dict[str, Any] = dict(kernel_init=orthogonal(np.sqrt(2)), bias_init=constant(0.0))
            actor = nn.tanh(nn.Dense(self.hidden, **dense)(actor))
            critic = nn.tanh(nn.Dense(self.hidden, **dense)(critic))
        mean = nn.Dense(self.action_dim, kernel_init=orthogonal(0.01), bias_init=constant(0.0))(actor)
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        value = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=constant(0.0))(critic)
        return mean, log_std, jnp.squeeze(value, -1)


OBS_CLIP = 10.0  # normalized observations are clipped, so an unseen state cannot blow up the network


def normalize_observations(stats: dict[str, jax.Array], obs: jax.Array) -> jax.Array:
    """(obs - mean) / sqrt(var + 1e-8), clipped to +-OBS_CLIP; the statistics carry no gradient."""
    stats = jax.lax.stop_gradient(stats)
    return jnp.clip((obs - stats["mean"]) / jnp.sqrt(stats["var"] + 1e-8), -OBS_CLIP, OBS_CLIP)


def update_observation_stats(stats: dict[str, jax.Array], obs: jax.Array) -> dict[str, jax.Array]:
    """Merge a batch `[B, D]` into running mean / variance / count (Chan et al.'s parallel update,
    as PureJaxRL's `NormalizeVecObservation`)."""
    batch_mean, batch_var, batch_count = obs.mean(0), obs.var(0), obs.shape[0]
    delta = batch_mean - stats["mean"]
    total = stats["count"] + batch_count
    mean = stats["mean"] + delta * batch_count / total
    m2 = stats["var"] * stats["count"] + batch_var * batch_count + delta**2 * stats["count"] * batch_count / total
    return {"mean": mean, "var": m2 / total, "count": total}


@dataclass(frozen=True)
class GaussianMLPPolicy:
    """A diagonal Gaussian policy with a critic head, for A2C on Brax. Actions are unbounded
    samples; the environment clips them to its control range (`envs/brax_env.py`)."""

    observation_shape: tuple[int, ...]
    action_dim: int
    hidden: int = 256
    layers: int = 2
    kind: str = "gaussian-mlp"

    def __post_init__(self):
        object.__setattr__(self, "observation_shape", tuple(self.observation_shape))

    @property
    def network(self) -> GaussianActorCritic:
        return GaussianActorCritic(self.action_dim, self.hidden, self.layers)

    def config(self) -> dict[str, Any]:
        config = _config_of(self)
        config["observation_shape"] = list(self.observation_shape)
        return config

    def init(self, key: jax.Array) -> dict[str, Any]:
        (size,) = self.observation_shape
        stats = {"mean": jnp.zeros(size), "var": jnp.ones(size), "count": jnp.float32(1e-4)}
        return {"network": self.network.init(key, jnp.zeros(size)), "obs_norm": stats}

    def distribution_and_value(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs `[..., D]` -> (mean `[..., A]`, log_std `[A]`, value `[...]`)."""
        return cast(
            tuple[jax.Array, jax.Array, jax.Array],
            self.network.apply(params["network"], normalize_observations(params["obs_norm"], obs.astype(jnp.float32))),
        )

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs `[..., D]` -> (actions `[..., A]`, values `[...]`)."""
        mean, log_std, value = self.distribution_and_value(params, obs)
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), value

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs `[..., D]`, actions `[..., A]` -> (log pi(a|s), entropy, value), each `[...]`."""
        mean, log_std, value = self.distribution_and_value(params, obs)
        log_prob = gaussian_log_prob(mean, log_std, actions)
        entropy = jnp.broadcast_to(jnp.sum(log_std + 0.5 * np.log(2 * np.pi * np.e)), log_prob.shape)
        return log_prob, entropy, value

    def value(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return self.distribution_and_value(params, obs)[2]

    def action(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> jax.Array:
        return self.sample(params, obs, key)[0]

    def log_prob(self, params: dict[str, Any], obs: jax.Array, actions: jax.Array) -> jax.Array:
        """log pi(a|s) `[...]`: the density OPE reweights by."""
        return self.evaluate(params, obs, actions)[0]

    def action_moments(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Per-dimension action mean and standard deviation, `[..., A]` each."""
        mean, log_std, _ = self.distribution_and_value(params, obs)
        return mean, jnp.broadcast_to(jnp.exp(log_std), mean.shape)

    def observe(self, params: dict[str, Any], obs: jax.Array) -> dict[str, Any]:
        """Params with the normalizer updated by a batch of observations `[..., D]`."""
        flat = obs.reshape((-1, obs.shape[-1])).astype(jnp.float32)
        return {**params, "obs_norm": update_observation_stats(params["obs_norm"], flat)}


@dataclass(frozen=True)
class MixedGaussianPolicy(GaussianMLPPolicy):
    """A Gaussian MLP policy pulled towards one favoured action and mixed with the uniform box
    policy: with probability epsilon the action is uniform on [-1, 1]^A, otherwise Gaussian with
    mean (1 - favour) mu(s) + favour a*. The continuous counterpart of `MixedCategoricalPolicy`
    (degraded candidates in `evagate.population.zoo`); same parameters as its base."""

    epsilon: float = 0.0
    favoured_action: tuple[float, ...] = ()
    favour: float = 0.0
    kind: str = "gaussian-mlp-mix"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "favoured_action", tuple(float(x) for x in self.favoured_action))
        if not (0.0 <= self.epsilon <= 1.0 and 0.0 <= self.favour <= 1.0):
            raise TypeError("epsilon and favour must lie in [0, 1]")
        if self.favour > 0.0 and len(self.favoured_action) != self.action_dim:
            raise TypeError("favoured_action must have one entry per action dimension")
        if not all(np.isfinite(self.favoured_action)) or any(abs(x) > 1.0 for x in self.favoured_action):
            raise TypeError("favoured_action must lie in the control range [-1, 1]")

    def config(self) -> dict[str, Any]:
        config = super().config()
        config["favoured_action"] = list(self.favoured_action)
        return config

    def _pulled_mean(self, mean: jax.Array) -> jax.Array:
        if self.favour == 0.0:
            return mean
        return (1.0 - self.favour) * mean + self.favour * jnp.asarray(self.favoured_action, jnp.float32)

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std, value = self.distribution_and_value(params, obs)
        gauss_key, uniform_key, pick_key = jax.random.split(key, 3)
        gaussian = self._pulled_mean(mean) + jnp.exp(log_std) * jax.random.normal(gauss_key, mean.shape)
        uniform = jax.random.uniform(uniform_key, mean.shape, minval=-1.0, maxval=1.0)
        pick_uniform = jax.random.bernoulli(pick_key, self.epsilon, mean.shape[:-1])[..., None]
        return jnp.where(pick_uniform, uniform, gaussian), value

    def log_prob(self, params: dict[str, Any], obs: jax.Array, actions: jax.Array) -> jax.Array:
        """The mixture's density: (1 - epsilon) N(a; mean', std) + epsilon 2^-A on the box."""
        mean, log_std, _ = self.distribution_and_value(params, obs)
        gaussian = gaussian_log_prob(self._pulled_mean(mean), log_std, actions)
        inside = jnp.all(jnp.abs(actions) <= 1.0, axis=-1)
        uniform = jnp.where(inside, -self.action_dim * np.log(2.0), -jnp.inf)
        if self.epsilon == 0.0:
            return gaussian
        return jnp.logaddexp(
            np.log1p(-self.epsilon) + gaussian if self.epsilon < 1.0 else -jnp.inf, np.log(self.epsilon) + uniform
        )

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        # Entropy of the Gaussian component only: a mixture's has no closed form, and nothing trains this kind.
        _, entropy, value = super().evaluate(params, obs, actions)
        return self.log_prob(params, obs, actions), entropy, value

    def action_moments(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The mixture's per-dimension action mean and standard deviation `[..., A]` each."""
        mean, log_std, _ = self.distribution_and_value(params, obs)
        pulled, var = self._pulled_mean(mean), jnp.exp(2.0 * log_std)
        w = self.epsilon
        mix_mean = (1.0 - w) * pulled
        second = (1.0 - w) * (var + pulled**2) + w / 3.0
        return mix_mean, jnp.sqrt(jnp.maximum(second - mix_mean**2, 0.0))


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, actions: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density: mean, actions `[..., A]`, log_std `[A]` -> `[...]`."""
    z = (actions - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)


@dataclass(frozen=True)
class UniformRandomPolicy:
    """Uniform over `num_actions`, no parameters: the base policy of a bootstrap suite (start
    states visited before any policy was trained), and the floor a gate must refuse."""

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


@dataclass(frozen=True)
class UniformBoxPolicy:
    """Uniform over the control range [-1, 1]^action_dim: the continuous bootstrap base policy."""

    action_dim: int
    kind: str = "uniform-box"

    def config(self) -> dict[str, Any]:
        return _config_of(self)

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


def action_fingerprint(policy: Any, params: Any, obs: jax.Array) -> jax.Array | None:
    """What a white-box policy would do at observations `[k, obs]`, without acting: its action
    probabilities `[k, A]` (discrete), or its action mean and standard deviation `[k, 2A]`
    (Gaussian; the uniform box policy's are those of U[-1, 1]). None where the kind exposes no
    action distribution. Zero environment steps."""
    if hasattr(policy, "action_probs"):
        return jax.vmap(lambda o: policy.action_probs(params, o))(obs)
    if hasattr(policy, "action_moments"):
        return jnp.concatenate(policy.action_moments(params, obs), axis=-1)
    if isinstance(policy, UniformBoxPolicy):
        k = obs.shape[0]
        return jnp.concatenate(
            [jnp.zeros((k, policy.action_dim)), jnp.full((k, policy.action_dim), 1.0 / np.sqrt(3.0))], axis=-1
        )
    return None


# --- perturbations of a policy (reference populations, population co-learning) ---------------


def noisy_params(params: Any, sigma: jax.Array | float, key: jax.Array) -> Any:
    """Each array plus Gaussian noise of `sigma` times its own standard deviation; an observation
    normaliser's statistics (`obs_norm`) are left as they are."""

    def add(path, leaf, leaf_key):
        if any(getattr(entry, "key", None) == "obs_norm" for entry in path):
            return leaf
        scale = jnp.where(jnp.std(leaf) > 0, jnp.std(leaf), 1e-2)
        return leaf + sigma * scale * jax.random.normal(leaf_key, leaf.shape, leaf.dtype)

    leaves, tree = jax.tree_util.tree_flatten_with_path(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        tree, [add(path, leaf, k) for (path, leaf), k in zip(leaves, keys, strict=False)]
    )


def perturbed_action(
    policy: Any, params: Any, obs: jax.Array, key: jax.Array, temperature: jax.Array, epsilon: jax.Array
) -> jax.Array:
    """One action `obs [*obs]` of the policy made `temperature` times more random and mixed with
    the uniform policy by `epsilon`."""
    pick_key, act_key = jax.random.split(key)
    if isinstance(policy, CategoricalMLPPolicy):
        logits = policy.logits_and_value(params, obs)[0]
        probs = (1.0 - epsilon) * jax.nn.softmax(logits / temperature) + epsilon / policy.num_actions
        return jax.random.categorical(act_key, jnp.log(probs))
    mean, log_std, _ = policy.distribution_and_value(params, obs)
    gauss_key, uniform_key = jax.random.split(act_key)
    gaussian = mean + temperature * jnp.exp(log_std) * jax.random.normal(gauss_key, mean.shape)
    uniform = jax.random.uniform(uniform_key, mean.shape, minval=-1.0, maxval=1.0)
    return jnp.where(jax.random.bernoulli(pick_key, epsilon), uniform, gaussian)


# The uniform policies hold no parameters; saved as bundles they are the floor every gate must refuse.
POLICY_KINDS = {
    "tabular": TabularPolicy,
    "categorical-mlp": CategoricalMLPPolicy,
    "gaussian-mlp": GaussianMLPPolicy,
    "categorical-mlp-mix": MixedCategoricalPolicy,
    "gaussian-mlp-mix": MixedGaussianPolicy,
    "uniform-random": UniformRandomPolicy,
    "uniform-box": UniformBoxPolicy,
}


def policy_from_config(kind: str, config: dict[str, Any]) -> Policy:
    """Rebuild a policy from its metadata. Raises KeyError / TypeError on an unknown kind or config."""
    return POLICY_KINDS[kind](**config)
