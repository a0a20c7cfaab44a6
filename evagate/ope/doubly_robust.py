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

from evagate.ope.importance import discounts, log_cumulative_weights, max_log_weight, weighted_sum_exp


def _values_at_next_step(state_values: jax.Array) -> jax.Array:
    """V(s_{t+1}) `[N, T]` from V(s_t) `[N, T]` (0 past the end, by the padding convention)."""
    return jnp.concatenate([state_values[:, 1:], jnp.zeros_like(state_values[:, :1])], axis=1)


def doubly_robust(
    log_ratios: jax.Array,
    rewards: jax.Array,
    q_taken: jax.Array,
    state_values: jax.Array,
    gamma: float,
    weights: jax.Array,
) -> jax.Array:
    """DR. log-ratios log rho_t, rewards, Q(s_t, a_t), V(s_t) `[N, T]` (0 past the end), weights `[N]` -> []."""
    assert log_ratios.shape == rewards.shape == q_taken.shape == state_values.shape
    log_w = log_cumulative_weights(log_ratios) + jnp.log(weights)[:, None]  # [N, T], in log space as IS's
    errors = (rewards + gamma * _values_at_next_step(state_values) - q_taken) * discounts(gamma, rewards.shape[1])
    corrections = weighted_sum_exp(log_w, errors)
    return (jnp.sum(weights * state_values[:, 0]) + corrections) / jnp.sum(weights)


def weighted_doubly_robust(
    log_ratios: jax.Array,
    rewards: jax.Array,
    q_taken: jax.Array,
    state_values: jax.Array,
    gamma: float,
    weights: jax.Array,
) -> jax.Array:
    """WDR: DR's second form with w_t^i -> c_i w_t^i / sum_j c_j w_t^j (c: trajectory weights)."""
    assert log_ratios.shape == rewards.shape == q_taken.shape == state_values.shape
    log_w = log_cumulative_weights(log_ratios) + jnp.log(weights)[:, None]  # [N, T]
    raw = jnp.exp(log_w - max_log_weight(log_w, axis=0))  # each step's largest weight divided out
    normalized = raw / jnp.sum(raw, axis=0)
    # w_{-1}: each trajectory's share of the weights before any action was taken.
    start = (weights / jnp.sum(weights))[:, None]
    previous = jnp.concatenate([start, normalized[:, :-1]], axis=1)
    terms = normalized * (rewards - q_taken) + previous * state_values  # [N, T]
    return jnp.sum(terms, axis=0) @ discounts(gamma, rewards.shape[1])
