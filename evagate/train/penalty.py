"""The predictability penalty's inputs from one A2C batch (Eq. 45): per step, the error e(s_D) of
the step's episode start, gamma^age and an importance weight; per assessment state, the chain-rule
weight c E_{s_D}[e dpsi/dg(h_A^i)] (see `losses.predictability_penalty`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from evagate.train.state import Episodes, Transition

sg = jax.lax.stop_gradient


class PenaltyInputs(NamedTuple):
    errors: jax.Array  # [T, N] e(s_D) of each step's episode start (0 where that start was not drawn)
    discounts: jax.Array  # [T, N] gamma^age
    step_weights: jax.Array  # [T, N] 0 where the start was not drawn, starts / drawn where it was
    weights: jax.Array  # [k] chain-rule weights, gradient stopped
    starts_drawn: jax.Array  # [] valid starts drawn
    starts_total: jax.Array  # [] valid starts in the batch
    squared_error: jax.Array  # [] zeta_hat^2: mean e(s_D)^2 over the drawn starts


def penalty_inputs(
    value_fn: Callable[[jax.Array], jax.Array],
    psi_and_grad_fn: Callable[[jax.Array], tuple[jax.Array, jax.Array]],
    batch: Transition,
    episodes_at_start: Episodes,
    key: jax.Array,
    starts: int,
    gamma: float,
) -> PenaltyInputs:
    """`value_fn(obs [P, *obs]) -> [P]` is the critic's V; `psi_and_grad_fn(obs [P, *obs])` gives
    psi(s; Xi_A) `[P]` and dpsi/dg(h_A) `[P, k]` for the current Xi_A. `batch` is `[T, N, ...]`.

    Candidates are the N episodes in progress when the batch began (their start states were
    carried in) and the episodes that start inside it, at step s >= 1 of an env whose step s - 1
    was done. `starts` of them are drawn uniformly without replacement; each drawn one stands for
    `candidates / drawn` of them (Horvitz-Thompson), so both estimates stay unbiased."""
    t_steps, n = batch.done.shape
    obs_shape = episodes_at_start.start_obs.shape[1:]
    assert batch.obs.shape == (t_steps, n, *obs_shape), f"batch [T, N, *obs], not {batch.obs.shape}"
    assert episodes_at_start.counted.shape == (n,), f"episodes [N], not {episodes_at_start.counted.shape}"
    first = jnp.zeros((t_steps, n), bool).at[1:].set(batch.done[:-1]).reshape(-1)  # [T * N]
    valid = jnp.concatenate([episodes_at_start.counted, first])  # [N + T * N] candidates
    candidate_obs = lambda i: jnp.where(
        (i < n).reshape((-1,) + (1,) * len(obs_shape)),
        episodes_at_start.start_obs[jnp.minimum(i, n - 1)],
        batch.obs.reshape((-1, *obs_shape))[jnp.maximum(i - n, 0)],
    )
    priority = jnp.where(valid, jax.random.uniform(key, valid.shape), -1.0)
    _, drawn = jax.lax.top_k(priority, starts)  # uniform without replacement among valid
    drawn_valid = valid[drawn]
    drawn_obs = candidate_obs(drawn)
    drawn_value = value_fn(drawn_obs)
    drawn_psi, drawn_grad = psi_and_grad_fn(drawn_obs)
    drawn_error = jnp.where(drawn_valid, drawn_value - drawn_psi, 0.0)  # [P]
    num_valid = valid.sum()
    num_drawn = drawn_valid.sum()
    # Scatter back to the candidates, then to each step through its episode's candidate.
    candidate_error = jnp.zeros(valid.shape).at[drawn].set(drawn_error)
    candidate_drawn = jnp.zeros(valid.shape, bool).at[drawn].set(drawn_valid)
    env_index = jnp.broadcast_to(jnp.arange(n), (t_steps, n))
    step_candidate = jnp.where(batch.start_step >= 0, n + batch.start_step * n + env_index, env_index)
    inverse_rate = num_valid / jnp.maximum(num_drawn, 1)
    step_weight = candidate_drawn[step_candidate] * inverse_rate
    errors = candidate_error[step_candidate]
    discounts = gamma ** batch.age.astype(jnp.float32)
    # The chain-rule weights c E_{s_D}[e dpsi/dg]: a sum over the episodes that start in the batch
    # (at its step 0 or later) per batch step, from the drawn ones by the inverse drawing rate. The
    # episodes in progress at the batch's first step give their steps' errors above but are left out
    # here: a long episode is likelier to straddle an edge, so averaging them in over-weights the
    # start states of long episodes (tests/test_penalty_gradient.py measures the bias).
    starts_here = jnp.concatenate([episodes_at_start.counted & (episodes_at_start.age == 0), first])[drawn]
    drawn_here = (drawn_valid & starts_here)[:, None]
    weights = jnp.sum(drawn_here * drawn_error[:, None] * drawn_grad, 0) * inverse_rate / (t_steps * n)  # [k]
    squared_error = jnp.sum(drawn_error**2) / jnp.maximum(num_drawn, 1)
    return PenaltyInputs(
        errors, discounts, step_weight.astype(jnp.float32), sg(weights), num_drawn, num_valid, sg(squared_error)
    )
