"""The training state: the runner state one update carries to the next, the predictor's ring
buffers, per-env episode bookkeeping and one batch step's transition (params separate from state)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Buffer(struct.PyTreeNode):
    """Ring buffer over updates: per slot, the episodes that finished in one update, each with the
    Xi_A of the policy it is paired with (`TrainConfig.assessment_pairing`)."""

    query_obs: jax.Array  # [m, Q, *obs] s_D
    returns: jax.Array  # [m, Q] g(h_D)
    valid: jax.Array  # [m, Q] bool
    assess_returns: jax.Array  # [m, Q, k] the paired policy's g(h_A^i), averaged over M
    policy_index: jax.Array  # [m, Q] update of the paired policy, -1 when empty
    cursor: jax.Array  # [] next slot to write

    @classmethod
    def empty(cls, slots: int, per_slot: int, obs_shape: tuple[int, ...], k: int) -> Buffer:
        return cls(
            query_obs=jnp.zeros((slots, per_slot, *obs_shape), jnp.float32),
            returns=jnp.zeros((slots, per_slot), jnp.float32),
            valid=jnp.zeros((slots, per_slot), bool),
            assess_returns=jnp.zeros((slots, per_slot, k), jnp.float32),
            policy_index=jnp.full((slots, per_slot), -1, jnp.int32),
            cursor=jnp.int32(0),
        )

    def add(self, query_obs, returns, valid, assess_returns, policy_index) -> Buffer:
        i = self.cursor
        return self.replace(
            query_obs=self.query_obs.at[i].set(query_obs),
            returns=self.returns.at[i].set(returns),
            valid=self.valid.at[i].set(valid),
            assess_returns=self.assess_returns.at[i].set(assess_returns),
            policy_index=self.policy_index.at[i].set(jnp.where(valid, policy_index, -1)),
            cursor=(i + 1) % self.returns.shape[0],
        )


class Episodes(struct.PyTreeNode):
    """Per-env bookkeeping of the episode in progress."""

    start_obs: jax.Array  # [N, *obs] s_D of the current episode
    age: jax.Array  # [N] steps since its start
    discounted: jax.Array  # [N] sum gamma^t r_t so far
    undiscounted: jax.Array  # [N] sum r_t so far (the episodic return that is reported)
    counted: jax.Array  # [N] bool: a whole episode from s_D (False for a staggered first episode)
    pair_xi: jax.Array  # [N, k] Xi_A of the policy this episode's return is paired with
    pair_policy: jax.Array  # [N] that policy's update


class RunnerState(struct.PyTreeNode):
    policy_params: Any
    policy_opt: Any
    predictor_params: Any
    predictor_opt: Any
    env_state: Any
    obs: jax.Array
    episodes: Episodes
    buffer: Buffer
    calibration: Buffer
    key: jax.Array
    update: jax.Array  # [] int32
    # Population co-learning only (None otherwise, so a run without it checkpoints as before):
    population: Buffer | None = None  # [slots, episodes] the copies' triples
    snapshots: Any = None  # policy params stacked [population_snapshots, ...]
    snapshot_count: jax.Array | None = None  # [] int32 snapshots pushed so far


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    value: jax.Array
    age: jax.Array  # steps since this step's episode started
    start_step: jax.Array  # batch step at which this episode started, -1 if before the batch
    finished_return: jax.Array  # g(h_D) so far: the episode's return where `done`
    finished_undiscounted: jax.Array
    counted: jax.Array  # this step's episode runs from s_D for the whole horizon (see stagger_episodes)
    pair_xi: jax.Array  # [k] Xi_A paired with this step's episode (see assessment_pairing)
    pair_policy: jax.Array


def fit_pool(buffer: Buffer, population: Buffer | None) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The predictor's fit data, flattened: query observations, returns, validity and Xi_A of the
    buffer's entries, then of the population's when there is one."""
    obs_shape, k = buffer.query_obs.shape[2:], buffer.assess_returns.shape[-1]
    parts = [buffer] if population is None else [buffer, population]
    return (
        jnp.concatenate([b.query_obs.reshape((-1, *obs_shape)) for b in parts]),
        jnp.concatenate([b.returns.reshape(-1) for b in parts]),
        jnp.concatenate([b.valid.reshape(-1) for b in parts]),
        jnp.concatenate([b.assess_returns.reshape((-1, k)) for b in parts]),
    )
