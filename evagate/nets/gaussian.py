"""The continuous policy kinds: `gaussian-mlp`, PureJaxRL's continuous actor-critic (2x256 tanh,
a state-independent log-std) behind a running observation normalizer whose statistics are part of
the parameters, so a bundle acts exactly as it did in training; and `gaussian-mlp-mix`, its
perturbation for reference zoos."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant, orthogonal

from evagate.nets.policy import MIXTURE, config_of, mixture_parts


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
        config = config_of(self)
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
    (degraded candidates in `evagate.population.zoo`); same parameters as its base.

    `weights_in_params` marks the form a compiled kernel holds (`shared_kernel_form`): the weights
    are read from the parameters, so the mixtures of one base share one program."""

    epsilon: float = 0.0
    favoured_action: tuple[float, ...] = ()
    favour: float = 0.0
    kind: str = "gaussian-mlp-mix"
    weights_in_params: bool = False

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

    def with_weights_in_params(self, params: dict[str, Any]) -> tuple[MixedGaussianPolicy, dict[str, Any]]:
        favoured = self.favoured_action or (0.0,) * self.action_dim
        weights = {
            "epsilon": jnp.float32(self.epsilon),
            "favour": jnp.float32(self.favour),
            "favoured_action": jnp.asarray(favoured, jnp.float32),
        }
        shared = replace(self, epsilon=0.0, favour=0.0, favoured_action=(), weights_in_params=True)
        return shared, {"policy": params, MIXTURE: weights}

    def _pulled_mean(self, mean: jax.Array, favour: Any, favoured_action: Any) -> jax.Array:
        if not self.weights_in_params and favour == 0.0:
            return mean
        return (1.0 - favour) * mean + favour * jnp.asarray(favoured_action, jnp.float32)

    def distribution_and_value(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The Gaussian component's (mean before the pull `[..., A]`, log_std `[A]`, value `[...]`)."""
        return super().distribution_and_value(mixture_parts(self, params)[0], obs)

    def sample(self, params: dict[str, Any], obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        _, epsilon, favour, favoured_action = mixture_parts(self, params)
        mean, log_std, value = self.distribution_and_value(params, obs)
        gauss_key, uniform_key, pick_key = jax.random.split(key, 3)
        gaussian = self._pulled_mean(mean, favour, favoured_action) + jnp.exp(log_std) * jax.random.normal(
            gauss_key, mean.shape
        )
        uniform = jax.random.uniform(uniform_key, mean.shape, minval=-1.0, maxval=1.0)
        pick_uniform = jax.random.bernoulli(pick_key, epsilon, mean.shape[:-1])[..., None]
        return jnp.where(pick_uniform, uniform, gaussian), value

    def log_prob(self, params: dict[str, Any], obs: jax.Array, actions: jax.Array) -> jax.Array:
        """The mixture's density: (1 - epsilon) N(a; mean', std) + epsilon 2^-A on the box."""
        _, epsilon, favour, favoured_action = mixture_parts(self, params)
        mean, log_std, _ = self.distribution_and_value(params, obs)
        gaussian = gaussian_log_prob(self._pulled_mean(mean, favour, favoured_action), log_std, actions)
        inside = jnp.all(jnp.abs(actions) <= 1.0, axis=-1)
        uniform = jnp.where(inside, -self.action_dim * np.log(2.0), -jnp.inf)
        # log(0) = -inf drops a component: epsilon 0 gives the Gaussian's density exactly, 1 the box's.
        return jnp.logaddexp(jnp.log1p(-jnp.float32(epsilon)) + gaussian, jnp.log(jnp.float32(epsilon)) + uniform)

    def evaluate(
        self, params: dict[str, Any], obs: jax.Array, actions: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        # Entropy of the Gaussian component only: a mixture's has no closed form, and nothing trains this kind.
        _, entropy, value = super().evaluate(params, obs, actions)
        return self.log_prob(params, obs, actions), entropy, value

    def action_moments(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The mixture's per-dimension action mean and standard deviation `[..., A]` each."""
        _, epsilon, favour, favoured_action = mixture_parts(self, params)
        mean, log_std, _ = self.distribution_and_value(params, obs)
        pulled, var = self._pulled_mean(mean, favour, favoured_action), jnp.exp(2.0 * log_std)
        mix_mean = (1.0 - epsilon) * pulled
        second = (1.0 - epsilon) * (var + pulled**2) + epsilon / 3.0
        return mix_mean, jnp.sqrt(jnp.maximum(second - mix_mean**2, 0.0))


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, actions: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density: mean, actions `[..., A]`, log_std `[A]` -> `[...]`."""
    z = (actions - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
