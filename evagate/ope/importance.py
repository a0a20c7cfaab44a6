"""The importance-sampling estimators of J (section 2; Precup et al. 2000; Thomas 2015).

Every estimator takes `[N, T]` arrays padded by the package's convention (see `evagate.ope`) and
trajectory `weights [N]`: ones for the estimate itself, multiplicities for a bootstrap resample,
so one function serves both. Plain forms are unbiased; the weighted (self-normalized) forms are
biased but consistent, with lower variance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def step_ratios(target_probs: jax.Array, behaviour_probs: jax.Array, mask: jax.Array) -> jax.Array:
    """rho_t = pi(a_t|s_t) / pi_b(a_t|s_t), 1 after the end: `[N, T]` x3 -> `[N, T]`."""
    assert target_probs.shape == behaviour_probs.shape == mask.shape, (target_probs.shape, behaviour_probs.shape)
    return jnp.where(mask, target_probs / jnp.where(mask, behaviour_probs, 1.0), 1.0)


def discounts(gamma: float, horizon: int) -> jax.Array:
    """gamma^t for t < horizon: `[T]`."""
    return gamma ** jnp.arange(horizon, dtype=jnp.float32)


def _mean(values: jax.Array, weights: jax.Array) -> jax.Array:
    return jnp.sum(weights * values) / jnp.sum(weights)


def trajectory_is(ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """TIS: mean_i g(h_i) prod_t rho_t^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    returns = rewards @ discounts(gamma, rewards.shape[1])  # [N]
    return _mean(jnp.prod(ratios, axis=1) * returns, weights)


def weighted_is(ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """WIS: sum_i W_i g(h_i) / sum_i W_i, W_i = prod_t rho_t^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    returns = rewards @ discounts(gamma, rewards.shape[1])
    w = weights * jnp.prod(ratios, axis=1)
    return jnp.sum(w * returns) / jnp.sum(w)


def per_decision_is(ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """PDIS: mean_i sum_t gamma^t r_t^i prod_{k<=t} rho_k^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    cumulative = jnp.cumprod(ratios, axis=1)  # w_t, [N, T]
    return _mean((cumulative * rewards) @ discounts(gamma, rewards.shape[1]), weights)


def weighted_per_decision_is(ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """WPDIS: sum_t gamma^t sum_i w_t^i r_t^i / sum_i w_t^i, normalized at each step t.

    Ended trajectories keep their last w_t (ratio 1) and add reward 0, so they stay in each
    step's normalizer, as the absorbing-state convention requires. `[N, T]` x2, `[N]` -> []."""
    cumulative = weights[:, None] * jnp.cumprod(ratios, axis=1)  # [N, T]
    per_step = jnp.sum(cumulative * rewards, axis=0) / jnp.sum(cumulative, axis=0)  # [T]
    return per_step @ discounts(gamma, rewards.shape[1])
