"""Training-time environment wrappers, written as unbatched pure functions (vmap them over envs):
an automatic reset after an episode ends, and the running statistics of each episode.

Adapters never reset by themselves (`evagate.envs.unroll` relies on it), so a training batch that
runs across episode ends goes through `auto_reset_step`, and keeps each episode's age and returns
with `track_episode`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from evagate.envs.base import EnvAdapter


class ResetStep(NamedTuple):
    """One step with automatic reset: where the episode ended, `obs` and `state` begin the next one."""

    obs: jax.Array  # the next observation: the reset one where `done`
    state: Any
    reward: jax.Array  # r_t of the step taken
    done: jax.Array  # bool: the step ended the episode


def auto_reset_step(
    env: EnvAdapter,
    env_params: Any,
    state: Any,
    action: jax.Array,
    step_key: jax.Array,
    reset_key: jax.Array,
    end: jax.Array | bool = False,
) -> ResetStep:
    """Step one env; if it terminated, was truncated or `end` holds (a time limit the caller keeps),
    continue from a fresh reset drawn with `reset_key`."""
    out = env.step(step_key, state, action, env_params)
    done = jnp.logical_or(jnp.logical_or(out.terminated, out.truncated), end)
    assert done.shape == (), f"one env at a time (vmap over envs), not done {done.shape}"
    reset_obs, reset_state = env.reset(reset_key, env_params)
    pick = lambda reset_leaf, step_leaf: jnp.where(done, reset_leaf, step_leaf)
    return ResetStep(
        obs=pick(reset_obs, out.obs),
        state=jax.tree_util.tree_map(pick, reset_state, out.state),
        reward=out.reward,
        done=done,
    )


class EpisodeStatistics(NamedTuple):
    """Of the episode in progress: steps taken and returns earned so far."""

    age: jax.Array  # int32
    discounted: jax.Array  # sum_t gamma^t r_t
    undiscounted: jax.Array  # sum_t r_t


def track_episode(
    stats: EpisodeStatistics, reward: jax.Array, done: jax.Array, gamma: float
) -> tuple[EpisodeStatistics, EpisodeStatistics]:
    """Add this step's reward -> (the returns up to and including this step, the statistics the
    next step starts from: zero where the episode ended). Works on any batch shape."""
    assert reward.shape == done.shape == stats.age.shape, (reward.shape, done.shape, stats.age.shape)
    discounted = stats.discounted + (gamma**stats.age) * reward
    undiscounted = stats.undiscounted + reward
    earned = EpisodeStatistics(stats.age, discounted, undiscounted)
    following = EpisodeStatistics(
        age=jnp.where(done, 0, stats.age + 1),
        discounted=jnp.where(done, 0.0, discounted),
        undiscounted=jnp.where(done, 0.0, undiscounted),
    )
    return earned, following
