"""The importance-sampling estimators of J (section 2; Precup et al. 2000; Thomas 2015).

Every estimator takes `[N, T]` arrays padded by the package's convention (see `evagate.ope`) and
trajectory `weights [N]`: ones for the estimate itself, multiplicities for a bootstrap resample,
so one function serves both. Plain forms are unbiased; the weighted (self-normalized) forms are
biased but consistent, with lower variance.

The estimators take per-step log-ratios, and products of ratios are formed in log space: over a
1000-step episode a product of float32 ratios overflows (1.2^1000) or underflows (0.8^1000) long
before the estimate does, and a single step's ratio of two narrow Gaussian densities can be past
float32's range (exp(89)) on its own. Self-normalized
forms divide the largest weight out before exponentiating, so they never overflow; plain forms
are `exp(m) * sum(exp(log w - m) ...)`, which overflows only where the estimate itself would.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def step_log_ratios(log_target: jax.Array, log_behaviour: jax.Array, mask: jax.Array) -> jax.Array:
    """log rho_t = log pi(a_t|s_t) - log pi_b(a_t|s_t), 0 after the end (ratio 1); -inf where pi
    gives the logged action no mass: `[N, T]` x3 -> `[N, T]`. Probabilities or densities alike."""
    assert log_target.shape == log_behaviour.shape == mask.shape, (log_target.shape, log_behaviour.shape)
    return jnp.where(mask, log_target - jnp.where(mask, log_behaviour, 0.0), 0.0)


def discounts(gamma: float, horizon: int) -> jax.Array:
    """gamma^t for t < horizon: `[T]`."""
    return gamma ** jnp.arange(horizon, dtype=jnp.float32)


def log_cumulative_weights(log_ratios: jax.Array) -> jax.Array:
    """log w_t = sum_{k<=t} log rho_k (-inf once a ratio is 0): `[N, T]` -> `[N, T]`."""
    return jnp.cumsum(log_ratios, axis=1)


def max_log_weight(log_w: jax.Array, axis=None) -> jax.Array:
    """The largest finite log-weight (0 where there is none), to divide out before exp."""
    top = jnp.max(jnp.where(jnp.isfinite(log_w), log_w, -jnp.inf), axis=axis, keepdims=True)
    return jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))


def weighted_sum_exp(log_w: jax.Array, values: jax.Array) -> jax.Array:
    """sum exp(log_w) * values, as exp(m) * sum exp(log_w - m) * values with m the largest log_w
    among the nonzero values (a huge weight on a zero reward must not wash out the rest). -> []"""
    m = max_log_weight(jnp.where(values != 0, log_w, -jnp.inf))
    inner = jnp.sum(jnp.where(values != 0, jnp.exp(log_w - m) * values, 0.0))
    return jnp.sign(inner) * jnp.exp(m.reshape(()) + jnp.log(jnp.abs(inner)))


def trajectory_is(log_ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """TIS: mean_i g(h_i) prod_t rho_t^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    returns = rewards @ discounts(gamma, rewards.shape[1])  # [N]
    log_w = log_cumulative_weights(log_ratios)[:, -1] + jnp.log(weights)
    return weighted_sum_exp(log_w, returns) / jnp.sum(weights)


def weighted_is(log_ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """WIS: sum_i W_i g(h_i) / sum_i W_i, W_i = prod_t rho_t^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    returns = rewards @ discounts(gamma, rewards.shape[1])
    log_w = log_cumulative_weights(log_ratios)[:, -1] + jnp.log(weights)
    w = jnp.exp(log_w - max_log_weight(log_w))
    return jnp.sum(w * returns) / jnp.sum(w)


def per_decision_is(log_ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """PDIS: mean_i sum_t gamma^t r_t^i prod_{k<=t} rho_k^i. `[N, T]`, `[N, T]`, `[N]` -> []."""
    log_w = log_cumulative_weights(log_ratios) + jnp.log(weights)[:, None]  # [N, T]
    return weighted_sum_exp(log_w, rewards * discounts(gamma, rewards.shape[1])) / jnp.sum(weights)


def weighted_per_decision_is(log_ratios: jax.Array, rewards: jax.Array, gamma: float, weights: jax.Array) -> jax.Array:
    """WPDIS: sum_t gamma^t sum_i w_t^i r_t^i / sum_i w_t^i, normalized at each step t.

    Ended trajectories keep their last w_t (ratio 1) and add reward 0, so they stay in each
    step's normalizer, as the absorbing-state convention requires. `[N, T]` x2, `[N]` -> []."""
    log_w = log_cumulative_weights(log_ratios) + jnp.log(weights)[:, None]  # [N, T]
    cumulative = jnp.exp(log_w - max_log_weight(log_w, axis=0))  # each step's largest weight divided out
    per_step = jnp.sum(cumulative * rewards, axis=0) / jnp.sum(cumulative, axis=0)  # [T]
    return per_step @ discounts(gamma, rewards.shape[1])
