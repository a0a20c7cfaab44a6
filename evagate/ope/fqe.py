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

Q is time-aware: Q_t(s, a), the value of acting from step t of an episode that the horizon T
ends (the table has one row per step; the networks take t / T as an input). The target after a
trajectory's last step is its reward alone, which is exact for both ways an episode ends in the
data: termination, and the horizon, which only the last step t = T - 1 reaches. (A
time-independent Q would treat a truncation as a termination at every step and converge to the
wrong value.)

Backups run to convergence: at least T of them (after k backups Q_0 holds the first k steps'
rewards, so fewer than T leave part of J out: at gamma 0.99, 100 backups hold at most 63% of the
discounted mass) and at least 100, then until a backup changes the estimate J by at most
`tolerance` times |J|, up to twice the minimum. The result says how many ran and whether the last change was within tolerance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

MIN_BACKUPS = 100


@dataclass(frozen=True)
class FQEConfig:
    min_backups: int = 0  # 0: max(T, 100): every step's reward reaches Q_0, and the network trains enough
    max_backups: int = 0  # 0: twice the minimum
    tolerance: float = 1e-3  # converged once a backup changes J by at most this times |J|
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


class FQERun(NamedTuple):
    params: Any
    backups: jax.Array  # int32 []: Bellman backups run
    change: jax.Array  # [] |J_k - J_{k-1}| of the last backup
    converged: jax.Array  # bool []: change <= tolerance |J|


def backup_limits(config: FQEConfig, horizon: int) -> tuple[int, int]:
    """(min, max) backups for data of `horizon` steps. The mlp regressor takes `fit_steps` Adam
    steps per backup, warm-started, so a short horizon still gets 100 backups of training."""
    low = config.min_backups or max(horizon, MIN_BACKUPS)
    return low, max(config.max_backups or 2 * low, low)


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
    config: FQEConfig,
    key: jax.Array,
) -> FQERun:
    """The FQE loop: `q_apply(params, obs) -> [N, T, A]` (Q_t at each logged state, t its
    position); `fit(params, targets, sample_weights, key) -> params` regresses Q_t(s_t, a_t) on
    `targets [N, T]` with `sample_weights [N, T]`."""
    assert rewards.ndim == 2 and mask.shape == rewards.shape and weights.shape == rewards.shape[:1]
    low, high = backup_limits(config, rewards.shape[1])
    sample_weights = jnp.where(mask, weights[:, None], 0.0)

    def backup(carry):
        params, done, previous, _ = carry
        values = state_values(q_apply(params, obs), policy_probs, mask)
        estimate = jnp.sum(weights * values[:, 0]) / jnp.sum(weights)  # J of the Q this backup starts from
        targets = bellman_targets(rewards, _shift(values), mask, gamma)
        params = fit(params, jax.lax.stop_gradient(targets), sample_weights, jax.random.fold_in(key, done))
        return params, done + 1, estimate, jnp.abs(estimate - previous)

    def keep_going(carry):
        _, done, estimate, change = carry
        return (done < high) & ((done < low) | ~(change <= config.tolerance * jnp.abs(estimate)))

    # The change is that of the backup before the last (each backup measures J once, on the Q it
    # starts from), so the loop stops one backup after the estimate settled.
    start = (q_params, jnp.int32(0), jnp.float32(jnp.inf), jnp.float32(jnp.inf))
    params, done, estimate, change = jax.lax.while_loop(keep_going, backup, start)
    return FQERun(params, done, change, change <= config.tolerance * jnp.abs(estimate))


def fqe_tabular(
    state_ids,
    actions,
    rewards,
    mask,
    policy_probs,
    gamma: float,
    weights: jax.Array,
    num_states: int,
    config: FQEConfig = FQEConfig(),
) -> tuple[jax.Array, FQERun]:
    """Tabular FQE: state ids, actions `[N, T]` int, ... -> (Q `[T, S, A]`, the run). Each cell
    (t, s, a) is the weighted mean target of its visits at step t; unvisited cells stay 0."""
    t, num_actions = rewards.shape[1], policy_probs.shape[-1]
    cells = t * num_states * num_actions
    cell = (jnp.arange(t)[None, :] * num_states + state_ids) * num_actions + actions  # [N, T]

    def q_apply(table, ids):
        return table[jnp.arange(ids.shape[1])[None, :], ids]  # Q_t(s_t, .) [N, T, A]

    def fit(table, targets, sample_weights, _key):
        total = jax.ops.segment_sum((sample_weights * targets).reshape(-1), cell.reshape(-1), cells)
        count = jax.ops.segment_sum(sample_weights.reshape(-1), cell.reshape(-1), cells)
        fitted = jnp.where(count > 0, total / jnp.where(count > 0, count, 1.0), table.reshape(-1))
        return fitted.reshape(t, num_states, num_actions)

    table = jnp.zeros((t, num_states, num_actions), jnp.float32)
    run = run_fqe(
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
        config,
        jax.random.PRNGKey(0),
    )
    return run.params, run


def step_fraction(shape: tuple[int, ...], position_axis: int, horizon: int) -> jax.Array:
    """t / T of each entry of an array `shape` whose axis `position_axis` is the step t -> `[*shape, 1]`."""
    steps = jnp.arange(shape[position_axis], dtype=jnp.float32) / horizon
    expand = (None,) * position_axis + (slice(None),) + (None,) * (len(shape) - position_axis - 1)
    return jnp.broadcast_to(steps[expand], shape)[..., None]


class StateActionQNetwork(nn.Module):
    """Q_t(s, a) of FQE for continuous actions: [observation, action, t / T] through ReLU layers -> `[...]`."""

    hidden: int

    @nn.compact
    def __call__(self, obs: jax.Array, actions: jax.Array, step: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs.astype(jnp.float32), actions.astype(jnp.float32), step], axis=-1)
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(1)(x)[..., 0]


@dataclass(frozen=True)
class FittedQ:
    """A fitted time-aware Q with the two evaluations the estimators need (discrete or continuous
    actions), on arrays `[N, T, ...]` whose second axis is the step t of the data's horizon."""

    network: nn.Module
    params: Any
    horizon: int
    run: FQERun
    candidate_actions: Any = None  # [N, T, C, A] for continuous actions

    def at_candidates(self, obs: jax.Array) -> jax.Array:
        """Q_t at each logged state's candidate actions `[N, T, C]` (all actions, when discrete)."""
        return _q_candidates(self.network, self.params, obs, self.candidate_actions, self.horizon)

    def at_actions(self, obs: jax.Array, actions: jax.Array) -> jax.Array:
        """Q_t(s_t, a_t) `[N, T]`."""
        return _q_taken(self.network, self.params, obs, actions, self.candidate_actions is not None, self.horizon)


def _q_candidates(network, params, obs, candidate_actions, horizon):
    step = step_fraction(obs.shape[:2], 1, horizon)
    if candidate_actions is None:
        return network.apply(params, obs, step)
    count = candidate_actions.shape[-2]
    tiled = jnp.broadcast_to(obs[..., None, :], (*obs.shape[:-1], count, obs.shape[-1]))
    return network.apply(params, tiled, candidate_actions, step_fraction(tiled.shape[:3], 1, horizon))


def _q_taken(network, params, obs, actions, continuous: bool, horizon):
    step = step_fraction(obs.shape[:2], 1, horizon)
    if continuous:
        return network.apply(params, obs, actions, step)
    return jnp.take_along_axis(network.apply(params, obs, step), actions[..., None], axis=-1)[..., 0]


class QNetwork(nn.Module):
    """Q_t(s, .) of FQE: [the flattened observation, t / T] through ReLU layers -> `[..., A]`."""

    num_actions: int
    hidden: int
    obs_rank: int

    @nn.compact
    def __call__(self, obs: jax.Array, step: jax.Array) -> jax.Array:
        x = obs.reshape((*obs.shape[: obs.ndim - self.obs_rank], -1)).astype(jnp.float32)
        x = jnp.concatenate([x, step], axis=-1)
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
        params = network.init(init_key, obs[0, 0], actions[0, 0], jnp.zeros(1))
    else:
        network = QNetwork(policy_probs.shape[-1], config.hidden, obs.ndim - 2)
        params = network.init(init_key, obs[0, 0], jnp.zeros(1))
    optimizer = optax.adam(config.lr)
    flat_obs = obs.reshape((n * t, *obs.shape[2:]))
    flat_actions = actions.reshape((n * t, *actions.shape[2:]))
    flat_steps = step_fraction((n, t), 1, t).reshape(n * t, 1)

    def fit(params, targets, sample_weights, fit_key):
        flat_targets, flat_weights = targets.reshape(-1), sample_weights.reshape(-1)
        # Minibatches drawn in proportion to the sample weights (padding never, a trajectory the
        # bootstrap drew twice twice as often), by inverting the CDF, computed once per fit.
        cdf = jnp.cumsum(flat_weights) / jnp.sum(flat_weights)

        def loss(p, index):
            if continuous:
                q = network.apply(p, flat_obs[index], flat_actions[index], flat_steps[index])
            else:
                q_all = network.apply(p, flat_obs[index], flat_steps[index])
                q = jnp.take_along_axis(q_all, flat_actions[index][:, None], axis=-1)[:, 0]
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

    q_apply = lambda p, o: _q_candidates(network, p, o, candidate_actions, t)
    run = run_fqe(q_apply, fit, params, obs, actions, rewards, mask, policy_probs, gamma, weights, config, loop_key)
    return FittedQ(network, run.params, t, run, candidate_actions)


def fqe_estimate(q_all: jax.Array, policy_probs: jax.Array, mask: jax.Array, weights: jax.Array) -> jax.Array:
    """J_FQE = mean_i V_0(s_0^i) from Q_t at the logged states `[N, T, A]` -> []."""
    start_values = state_values(q_all, policy_probs, mask)[:, 0]
    return jnp.sum(weights * start_values) / jnp.sum(weights)


def q_at_taken_actions(q_all: jax.Array, actions: jax.Array, mask: jax.Array) -> jax.Array:
    """Q_t(s_t, a_t) `[N, T]` (0 past the end) from `[N, T, A]`."""
    return jnp.where(mask, jnp.take_along_axis(q_all, actions[..., None], axis=-1)[..., 0], 0.0)
