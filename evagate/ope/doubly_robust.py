"""Doubly robust estimators (Jiang & Li 2016; Thomas & Brunskill 2016) on a model's Q and V.

The per-decision form of section 2:

    J_DR = mean_i [ V(s_0) + sum_t gamma^t w_t (r_t + gamma V(s_{t+1}) - Q(s_t, a_t)) ],

which equals sum_t gamma^t [w_t r_t - (w_t Q(s_t, a_t) - w_{t-1} V(s_t))] with w_{-1} = 1. WDR
replaces each w_t by its self-normalized w_t / sum_j w_t^j. Unbiased (DR) when either the ratios
or the model are exact; with the exact Q, deterministic transitions and rewards, every correction
term is zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evagate.ope.importance import discounts


def _values_at_next_step(state_values: jax.Array) -> jax.Array:
    """V(s_{t+1}) `[N, T]` from V(s_t) `[N, T]` (0 past the end, by the padding convention)."""
    return jnp.concatenate([state_values[:, 1:], jnp.zeros_like(state_values[:, :1])], axis=1)


def doubly_robust(
    ratios: jax.Array, rewards: jax.Array, q_taken: jax.Array, state_values: jax.Array, gamma: float, weights: jax.Array
) -> jax.Array:
    """DR. ratios, rewards, Q(s_t, a_t), V(s_t) `[N, T]` (0 past the end), weights `[N]` -> []."""
    assert ratios.shape == rewards.shape == q_taken.shape == state_values.shape
    cumulative = jnp.cumprod(ratios, axis=1)
    corrections = cumulative * (rewards + gamma * _values_at_next_step(state_values) - q_taken)
    per_trajectory = state_values[:, 0] + corrections @ discounts(gamma, rewards.shape[1])
    return jnp.sum(weights * per_trajectory) / jnp.sum(weights)


def weighted_doubly_robust(
    ratios: jax.Array, rewards: jax.Array, q_taken: jax.Array, state_values: jax.Array, gamma: float, weights: jax.Array
) -> jax.Array:
    """WDR: DR's second form with w_t^i -> c_i w_t^i / sum_j c_j w_t^j (c: trajectory weights)."""
    assert ratios.shape == rewards.shape == q_taken.shape == state_values.shape
    raw = weights[:, None] * jnp.cumprod(ratios, axis=1)  # [N, T]
    normalized = raw / jnp.sum(raw, axis=0)
    # w_{-1}: each trajectory's share of the weights before any action was taken.
    start = (weights / jnp.sum(weights))[:, None]
    previous = jnp.concatenate([start, normalized[:, :-1]], axis=1)
    terms = normalized * (rewards - q_taken) + previous * state_values  # [N, T]
    return jnp.sum(terms, axis=0) @ discounts(gamma, rewards.shape[1])
