"""envs/gymnax_env.py: MinAtar through the adapter protocol, and stored-state round trips."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.envs.base import StoredStateError
from evagate.envs.registry import make_env
from evagate.envs.rollout import assessment_fn
from evagate.nets.policy import CategoricalMLPPolicy

GAMES = {
    "gymnax:Breakout-MinAtar": ((10, 10, 4), 3),
    "gymnax:Asterix-MinAtar": ((10, 10, 4), 5),
    "gymnax:Freeway-MinAtar": ((10, 10, 7), 3),
    "gymnax:SpaceInvaders-MinAtar": ((10, 10, 6), 4),
}


@pytest.mark.parametrize("env_id", sorted(GAMES))
def test_spaces(env_id):
    env = make_env(env_id)
    shape, actions = GAMES[env_id]
    assert env.observation_shape == shape and env.action_space.n == actions


def _states_after(env, steps: int, k: int):
    """k states reached by random play, so they are not all start states."""
    params = env.default_params()

    def play(key):
        obs, state = env.reset(key, params)

        def step(carry, step_key):
            state = carry
            a_key, e_key = jax.random.split(step_key)
            action = jax.random.randint(a_key, (), 0, env.action_space.n)
            return env.step(e_key, state, action, params).state, None

        return jax.lax.scan(step, state, jax.random.split(key, steps))[0]

    return jax.vmap(play)(jax.random.split(jax.random.PRNGKey(3), k))


@pytest.mark.slow
def test_stored_states_round_trip_bit_exactly_through_npz(tmp_path):
    env = make_env("gymnax:Breakout-MinAtar")
    states = _states_after(env, 15, 4)
    np.savez(tmp_path / "s.npz", **env.state_arrays(states))
    with np.load(tmp_path / "s.npz", allow_pickle=False) as npz:
        back = env.stored_states({name: npz[name] for name in npz.files})
    same = jax.tree_util.tree_map(lambda a, b: bool(jnp.array_equal(a, b)) and a.dtype == b.dtype, states, back)
    assert all(jax.tree_util.tree_leaves(same))
    # reset_to restarts the clock and reproduces the observation of the stored state.
    params = env.default_params()
    obs, started = jax.vmap(lambda s: env.reset_to(s, params))(back)
    assert np.all(np.asarray(started.time) == 0)
    expected = jax.vmap(lambda s: env._env.get_obs(s, params))(states)
    np.testing.assert_array_equal(obs, expected)


@pytest.mark.slow
def test_restarts_from_a_stored_state_reproduce_the_trajectory():
    """Same stored state, same key: the same assessment returns, twice, for each state."""
    env = make_env("gymnax:Asterix-MinAtar")
    states = env.stored_states(env.state_arrays(_states_after(env, 10, 3)))
    policy = CategoricalMLPPolicy(observation_shape=env.observation_shape, num_actions=env.action_space.n)
    params = policy.init(jax.random.PRNGKey(0))
    assess = assessment_fn(env, policy, 10, 1.0, 2)
    first = assess(params, env.default_params(), states, jax.random.PRNGKey(5))[1]
    second = assess(params, env.default_params(), states, jax.random.PRNGKey(5))[1]
    assert first.shape == (3, 2)
    np.testing.assert_array_equal(first, second)


@pytest.mark.slow
def test_stored_states_that_do_not_fit_are_refused():
    env = make_env("gymnax:Breakout-MinAtar")
    arrays = env.state_arrays(_states_after(env, 1, 2))
    with pytest.raises(StoredStateError, match="missing fields \\['ball_x'\\]"):
        env.stored_states({key: value for key, value in arrays.items() if key != "ball_x"})
    wrong = dict(arrays, brick_map=np.zeros((2, 5, 5), np.float32))
    with pytest.raises(StoredStateError, match="field 'brick_map' has shape"):
        env.stored_states(wrong)
    freeway = make_env("gymnax:Freeway-MinAtar")
    with pytest.raises(StoredStateError, match="do not fit gymnax:Freeway-MinAtar"):
        freeway.stored_states(arrays)
