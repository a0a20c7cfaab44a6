"""Fitted Q-evaluation (Le et al. 2019): Q of the evaluation policy by repeated regression on
Bellman targets built from logged transitions, then J = mean_i sum_a pi(a|s_0^i) Q(s_0^i, a).

One iteration loop serves two regressors: `tabular` (a table over state ids, fitted exactly: the
weighted mean target of each visited (s, a), i.e. least squares on one-hot features, so it
converges to the Q of the data's maximum-likelihood MDP) and `mlp` (a 2 x 64 ReLU network on
the observation, fitted by Adam on minibatches, for MinAtar and Brax).

Discrete actions: the network gives Q(s, .) over all actions and V(s) = sum_a pi(a|s) Q(s, a).
Continuous actions: the network takes (s, a) and V(s) is the mean of Q(s, a_c) over C actions
sampled from pi(.|s) once per logged state (`candidate_actions`); one code path serves both, as
"Q at C candidate actions with weights pi(a_c|s)" (C = A with pi's probabilities, or C samples
with weights 1 / C).

The target after a trajectory's last step is its reward alone: the data's episodes end by
termination or at the suite's horizon, and J counts neither what follows termination nor what
follows the horizon. A time-independent Q is therefore biased near the horizon when episodes are
truncated there; that is FQE's own approximation, kept as the paper's baseline has it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax


@dataclass(frozen=True)
class FQEConfig:
    iterations: int = 100  # Bellman backups: enough to reach about 1 / (1 - gamma) steps ahead
    # mlp regressor only: Adam steps on minibatches per backup
    hidden: int = 64
    fit_steps: int = 20
    minibatch: int = 512
    lr: float = 1e-3


def bellman_targets(rewards: jax.Array, next_state_values: jax.Array, mask: jax.Array, gamma: float) -> jax.Array:
    """r_t + gamma V(s_{t+1}), with V = 0 after the last step: `[N, T]` x3 -> `[N, T]`.

    next_state_values[:, t] is sum_a pi(a|s_{t+1}) Q(s_{t+1}, a) for t + 1 inside the data."""
    assert rewards.shape == next_state_values.shape == mask.shape
    has_next = jnp.concatenate([mask[:, 1:], jnp.zeros_like(mask[:, :1])], axis=1)
    return jnp.where(mask, rewards + gamma * jnp.where(has_next, next_state_values, 0.0), 0.0)


def state_values(q_all: jax.Array, policy_probs: jax.Array, mask: jax.Array) -> jax.Array:
    """V(s_t) = sum_a pi(a|s_t) Q(s_t, a), 0 past the end: `[N, T, A]` x2, `[N, T]` -> `[N, T]`."""
    return jnp.where(mask, jnp.sum(q_all * policy_probs, axis=-1), 0.0)


def _shift(values: jax.Array) -> jax.Array:
    return jnp.concatenate([values[:, 1:], jnp.zeros_like(values[:, :1])], axis=1)


def run_fqe(
    q_apply: Callable,
    fit: Callable,
    q_params: Any,
    obs,
    actions,
    rewards,
    mask,
    policy_probs,
    gamma: float,
    weights: jax.Array,
    iterations: int,
    key: jax.Array,
) -> Any:
    """The FQE loop: `q_apply(params, obs) -> [N, T, A]`; `fit(params, targets, sample_weights, key)
    -> params` regresses Q(s_t, a_t) on `targets [N, T]` with `sample_weights [N, T]`."""
    sample_weights = jnp.where(mask, weights[:, None], 0.0)

    def iteration(params, iteration_key):
        values = state_values(q_apply(params, obs), policy_probs, mask)
        targets = bellman_targets(rewards, _shift(values), mask, gamma)
        return fit(params, jax.lax.stop_gradient(targets), sample_weights, iteration_key), None

    params, _ = jax.lax.scan(iteration, q_params, jax.random.split(key, iterations))
    return params


def fqe_tabular(
    state_ids,
    actions,
    rewards,
    mask,
    policy_probs,
    gamma: float,
    weights: jax.Array,
    num_states: int,
    iterations: int = 200,
) -> jax.Array:
    """Tabular FQE: state ids, actions `[N, T]` int, ... -> Q `[S, A]`. Unvisited pairs stay 0."""
    num_actions = policy_probs.shape[-1]
    cell = state_ids * num_actions + actions  # [N, T]

    def q_apply(table, ids):
        return table[ids]  # [N, T, A]

    def fit(table, targets, sample_weights, _key):
        total = jax.ops.segment_sum((sample_weights * targets).reshape(-1), cell.reshape(-1), num_states * num_actions)
        count = jax.ops.segment_sum(sample_weights.reshape(-1), cell.reshape(-1), num_states * num_actions)
        fitted = jnp.where(count > 0, total / jnp.where(count > 0, count, 1.0), table.reshape(-1))
        return fitted.reshape(num_states, num_actions)

    table = jnp.zeros((num_states, num_actions), jnp.float32)
    return run_fqe(
        q_apply,
        fit,
        table,
        state_ids,
        actions,
        rewards,
        mask,
        policy_probs,
        gamma,
        weights,
        iterations,
        jax.random.PRNGKey(0),
    )


class StateActionQNetwork(nn.Module):
    """Q(s, a) of FQE for continuous actions: [observation, action] through ReLU layers -> `[...]`."""

    hidden: int

    @nn.compact
    def __call__(self, obs: jax.Array, actions: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs.astype(jnp.float32), actions.astype(jnp.float32)], axis=-1)
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(1)(x)[..., 0]


@dataclass(frozen=True)
class FittedQ:
    """A fitted Q with the two evaluations the estimators need (discrete or continuous actions)."""

    network: nn.Module
    params: Any
    candidate_actions: Any = None  # [N, T, C, A] for continuous actions

    def at_candidates(self, obs: jax.Array) -> jax.Array:
        """Q at each logged state's candidate actions `[N, T, C]` (all actions, when discrete)."""
        return _q_candidates(self.network, self.params, obs, self.candidate_actions)

    def at_actions(self, obs: jax.Array, actions: jax.Array) -> jax.Array:
        """Q(s_t, a_t) `[N, T]`."""
        return _q_taken(self.network, self.params, obs, actions, self.candidate_actions is not None)


def _q_candidates(network, params, obs, candidate_actions):
    if candidate_actions is None:
        return network.apply(params, obs)
    count = candidate_actions.shape[-2]
    tiled = jnp.broadcast_to(obs[..., None, :], (*obs.shape[:-1], count, obs.shape[-1]))
    return network.apply(params, tiled, candidate_actions)


def _q_taken(network, params, obs, actions, continuous: bool):
    if continuous:
        return network.apply(params, obs, actions)
    return jnp.take_along_axis(network.apply(params, obs), actions[..., None], axis=-1)[..., 0]


class QNetwork(nn.Module):
    """Q(s, .) of FQE: the flattened observation through ReLU layers -> `[..., A]`."""

    num_actions: int
    hidden: int
    obs_rank: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs.reshape((*obs.shape[: obs.ndim - self.obs_rank], -1)).astype(jnp.float32)
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.num_actions)(x)


def fqe_mlp(
    obs,
    actions,
    rewards,
    mask,
    policy_probs,
    gamma: float,
    weights: jax.Array,
    key: jax.Array,
    config: FQEConfig = FQEConfig(),
    candidate_actions: jax.Array | None = None,
) -> FittedQ:
    """Neural FQE on observations `[N, T, *obs]` and actions `[N, T]` (discrete) or `[N, T, A]`
    with `candidate_actions [N, T, C, A]` sampled from the evaluated policy (continuous);
    `policy_probs [N, T, C]` weighs the candidates. -> the fitted Q."""
    n, t = actions.shape[:2]
    continuous = candidate_actions is not None
    init_key, loop_key = jax.random.split(key)
    network: nn.Module
    if continuous:
        network = StateActionQNetwork(config.hidden)
        params = network.init(init_key, obs[0, 0], actions[0, 0])
    else:
        network = QNetwork(policy_probs.shape[-1], config.hidden, obs.ndim - 2)
        params = network.init(init_key, obs[0, 0])
    optimizer = optax.adam(config.lr)
    flat_obs = obs.reshape((n * t, *obs.shape[2:]))
    flat_actions = actions.reshape((n * t, *actions.shape[2:]))

    def fit(params, targets, sample_weights, fit_key):
        flat_targets, flat_weights = targets.reshape(-1), sample_weights.reshape(-1)
        # Minibatches drawn in proportion to the sample weights (padding never, a trajectory the
        # bootstrap drew twice twice as often), by inverting the CDF, computed once per fit.
        cdf = jnp.cumsum(flat_weights) / jnp.sum(flat_weights)

        def loss(p, index):
            q = _q_taken(network, p, flat_obs[index], flat_actions[index], continuous)
            return jnp.mean((q - flat_targets[index]) ** 2)

        def step(carry, step_key):
            p, opt_state = carry
            index = jnp.minimum(
                jnp.searchsorted(cdf, jax.random.uniform(step_key, (config.minibatch,)), side="right"), n * t - 1
            )
            grads = jax.grad(loss)(p, index)
            updates, opt_state = optimizer.update(grads, opt_state, p)
            return (optax.apply_updates(p, updates), opt_state), None

        (params, _), _ = jax.lax.scan(
            step, (params, optimizer.init(params)), jax.random.split(fit_key, config.fit_steps)
        )
        return params

    q_apply = lambda p, o: _q_candidates(network, p, o, candidate_actions)
    params = run_fqe(
        q_apply, fit, params, obs, actions, rewards, mask, policy_probs, gamma, weights, config.iterations, loop_key
    )
    return FittedQ(network, params, candidate_actions)


def fqe_estimate(q_all: jax.Array, policy_probs: jax.Array, mask: jax.Array, weights: jax.Array) -> jax.Array:
    """J_FQE = mean_i V(s_0^i) from Q at the logged states `[N, T, A]` -> []."""
    start_values = state_values(q_all, policy_probs, mask)[:, 0]
    return jnp.sum(weights * start_values) / jnp.sum(weights)


def q_at_taken_actions(q_all: jax.Array, actions: jax.Array, mask: jax.Array) -> jax.Array:
    """Q(s_t, a_t) `[N, T]` (0 past the end) from `[N, T, A]`."""
    return jnp.where(mask, jnp.take_along_axis(q_all, actions[..., None], axis=-1)[..., 0], 0.0)
