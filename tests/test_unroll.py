"""evagate.envs.unroll: the one fixed-horizon, alive-masked unroll every rollout goes through, on
a counting environment whose returns are worked by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evagate.envs.base import EnvStep
from evagate.envs.unroll import discounted_sum, unroll, unroll_batch


class Counter:
    """State t; reward t + action; the episode terminates on the step that leaves t = 2."""

    def step(self, key, state, action, params):
        return EnvStep(
            obs=jnp.float32(state + 1),
            state=state + 1,
            reward=jnp.float32(state) + action,
            terminated=state + 1 == 3,
            truncated=jnp.bool_(False),
        )


def test_steps_after_the_end_are_marked_dead_and_left_out_of_the_return():
    """Horizon 5, action 0: rewards 0, 1, 2 then (still stepping) 3, 4; alive for t = 0, 1, 2 only.
    With gamma 0.5 the return is 0 + 0.5 * 1 + 0.25 * 2 = 1."""
    act = lambda obs, key: (jnp.float32(0.0), None)
    rewards, alive = unroll(
        Counter(), None, act, jnp.float32(0), 0, jax.random.PRNGKey(0), 5, lambda s: (s.reward, s.alive)
    )
    np.testing.assert_array_equal(rewards, [0.0, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(alive, [True, True, True, False, False])
    assert float(discounted_sum(rewards, alive, 0.5)) == 1.0
    assert float(discounted_sum(rewards, jnp.ones(5, bool), 1.0)) == 10.0
    # Whatever the steps after the end give, even NaN (a NaN action sent after it), adds nothing.
    after_end = jnp.array([0.0, 1.0, 2.0, jnp.nan, jnp.inf])
    assert float(discounted_sum(after_end, alive, 0.5)) == 1.0


def test_each_step_records_what_the_policy_saw_and_acts_on_the_first_half_of_its_key():
    """The record holds o_t and s_t before the step; the action's key is the first of the two the
    step's key splits into (the environment gets the second), and the step keys are split(key, H)."""
    key = jax.random.PRNGKey(3)
    act = lambda obs, act_key: (obs * 10.0, act_key)
    obs, states, actions, keys = unroll(
        Counter(), None, act, jnp.float32(0), 0, key, 3, lambda s: (s.obs, s.state, s.action, s.info)
    )
    np.testing.assert_array_equal(obs, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(states, [0, 1, 2])
    np.testing.assert_array_equal(actions, [0.0, 10.0, 20.0])
    expected = [jax.random.split(step_key)[0] for step_key in jax.random.split(key, 3)]
    np.testing.assert_array_equal(keys, np.stack(expected))


def test_a_batch_unrolls_each_episode_from_its_own_state_and_key():
    """Two episodes side by side, from t = 0 and t = 2 (which terminates on its first step), horizon
    3, action = obs: rewards t + obs = 2t, so [0, 2, 4] and [4, 6, 8]; alive [T, T, T] and [T, F, F].
    Episode b's action keys are those `unroll` gives `keys[b]`."""
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    act = lambda obs, act_key: (obs, act_key)
    rewards, alive, act_keys = unroll_batch(
        Counter(),
        None,
        act,
        jnp.float32([0, 2]),
        jnp.int32([0, 2]),
        keys,
        3,
        lambda s: (s.reward, s.alive, s.info),
    )
    np.testing.assert_array_equal(rewards, [[0.0, 2.0, 4.0], [4.0, 6.0, 8.0]])
    np.testing.assert_array_equal(alive, [[True, True, True], [True, False, False]])
    for b in range(2):
        expected = [jax.random.split(step_key)[0] for step_key in jax.random.split(keys[b], 3)]
        np.testing.assert_array_equal(act_keys[b], np.stack(expected))
    lone = unroll(Counter(), None, act, jnp.float32(2), jnp.int32(2), keys[1], 3, lambda s: (s.reward, s.alive))
    np.testing.assert_array_equal(lone[0], rewards[1])
    np.testing.assert_array_equal(lone[1], alive[1])
