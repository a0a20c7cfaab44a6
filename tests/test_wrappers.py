"""evagate.envs.wrappers: the automatic reset training's batch steps through, and the per-episode
statistics it keeps, on a counting environment whose values are worked by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evagate.envs.base import EnvStep
from evagate.envs.wrappers import EpisodeStatistics, auto_reset_step, track_episode


class Counter:
    """State t; reward t + action; the episode terminates on the step that leaves t = 2. A reset
    starts at 100 + (the first bit of its key), so a reset is told apart from a step."""

    def reset(self, key, params):
        start = 100 + jax.random.bernoulli(key).astype(jnp.int32)
        return jnp.float32(start), start

    def step(self, key, state, action, params):
        return EnvStep(
            obs=jnp.float32(state + 1),
            state=state + 1,
            reward=jnp.float32(state) + action,
            terminated=state + 1 == 3,
            truncated=jnp.bool_(False),
        )


def test_a_step_that_ends_the_episode_continues_from_a_reset_drawn_with_the_reset_key():
    env, key = Counter(), jax.random.PRNGKey(0)
    reset_obs, reset_state = env.reset(key, None)
    ongoing = auto_reset_step(env, None, jnp.int32(0), jnp.float32(0.5), key, key)
    assert (float(ongoing.obs), int(ongoing.state), float(ongoing.reward), bool(ongoing.done)) == (1.0, 1, 0.5, False)
    ended = auto_reset_step(env, None, jnp.int32(2), jnp.float32(0.0), key, key)
    assert bool(ended.done) and float(ended.reward) == 2.0  # the reward is the last step's
    assert (float(ended.obs), int(ended.state)) == (float(reset_obs), int(reset_state))


def test_the_callers_time_limit_ends_an_episode_the_env_would_continue():
    batch = jax.vmap(
        lambda s, end: auto_reset_step(
            Counter(), None, s, jnp.float32(0.0), jax.random.PRNGKey(1), jax.random.PRNGKey(1), end
        )
    )
    out = batch(jnp.array([0, 0, 2]), jnp.array([False, True, False]))
    np.testing.assert_array_equal(out.done, [False, True, True])
    assert int(out.state[0]) == 1 and int(out.state[1]) >= 100 and int(out.state[2]) >= 100


def test_an_episodes_returns_run_through_its_end_and_the_next_starts_from_zero():
    """gamma 0.5, rewards 2, 4, 8 with the episode ending at the second step: the first episode
    earns 2 + 0.5 * 4 = 4 (undiscounted 6); the next starts at age 0 and earns 8."""
    stats = EpisodeStatistics(age=jnp.int32(0), discounted=jnp.float32(0.0), undiscounted=jnp.float32(0.0))
    earned, stats = track_episode(stats, jnp.float32(2.0), jnp.bool_(False), 0.5)
    assert (int(earned.age), float(earned.discounted), float(earned.undiscounted)) == (0, 2.0, 2.0)
    earned, stats = track_episode(stats, jnp.float32(4.0), jnp.bool_(True), 0.5)
    assert (int(earned.age), float(earned.discounted), float(earned.undiscounted)) == (1, 4.0, 6.0)
    assert (int(stats.age), float(stats.discounted), float(stats.undiscounted)) == (0, 0.0, 0.0)
    earned, stats = track_episode(stats, jnp.float32(8.0), jnp.bool_(False), 0.5)
    assert (float(earned.discounted), int(stats.age)) == (8.0, 1)
