"""Brax adapter: exact restarts from stored states, backends in the id, the missing-extra message."""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.envs.ids import env_id_problem
from evagate.envs.registry import make_env
from evagate.errors import EnvironmentSpecError

pytest.importorskip("brax")

_STEPS: dict = {}


def _step(env, params):
    """One jitted step per env, shared by the tests (each compile costs seconds); the time limit is
    an argument (a leaf of the params), so another horizon does not compile again."""
    if env.env_id not in _STEPS:
        _STEPS[env.env_id] = jax.jit(env.step)
    return lambda k, s, a: _STEPS[env.env_id](k, s, a, params)


def _run(env, state, key, steps, params):
    """Rewards, observations and dones of `steps` steps with actions drawn from `key` (beyond the
    control range, so the adapter's clipping is exercised)."""
    step = _step(env, params)
    rewards, observations, dones = [], [], []
    for k in jax.random.split(key, steps):
        out = step(k, state, jax.random.uniform(k, env.action_space.shape, minval=-1.5, maxval=1.5))
        state = out.state
        rewards.append(np.asarray(out.reward))
        observations.append(np.asarray(out.obs))
        dones.append(bool(out.terminated | out.truncated))
    return np.array(rewards), np.array(observations), dones


@pytest.mark.parametrize("env_id", ["brax:reacher", "brax:ant"])
@pytest.mark.slow
def test_stored_states_restart_bit_exactly(env_id, tmp_path):
    env = make_env(env_id)
    params = env.with_time_limit(env.default_params(), 1000)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = _step(env, params)
    for k in jax.random.split(jax.random.PRNGKey(2), 15):  # a mid-episode state, as suites store
        state = step(k, state, jax.random.uniform(k, env.action_space.shape, minval=-1, maxval=1)).state
    arrays = env.state_arrays(jax.tree_util.tree_map(lambda x: x[None], state))
    np.savez(tmp_path / "s.npz", **arrays)
    with np.load(tmp_path / "s.npz", allow_pickle=False) as npz:
        restored = jax.tree_util.tree_map(lambda x: x[0], env.stored_states(dict(npz)))
    assert sum(a.nbytes for a in arrays.values()) < 4096  # 1-3 KB per state
    _, started = env.reset_to(restored, params)
    assert int(started.time) == 0  # the suite's horizon counts from the assessment start
    original = _run(env, state, jax.random.PRNGKey(3), 30, params)
    again = _run(env, started, jax.random.PRNGKey(3), 30, params)
    np.testing.assert_array_equal(original[0], again[0])
    np.testing.assert_array_equal(original[1], again[1])
    assert original[2] == again[2]


@pytest.mark.slow
def test_a_restart_from_q_and_qd_alone_is_not_exact_on_spring():
    """Why the whole pipeline state is stored: `pipeline_init(q, qd)` loses spring's velocity
    state, and Ant's rewards differ from the first step."""
    env = make_env("brax:ant")
    params = env.with_time_limit(env.default_params(), 1000)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = _step(env, params)
    for k in jax.random.split(jax.random.PRNGKey(2), 15):
        state = step(k, state, jax.random.uniform(k, env.action_space.shape, minval=-1, maxval=1)).state
    rebuilt = state.replace(pipeline_state=env._env.pipeline_init(state.pipeline_state.q, state.pipeline_state.qd))
    original = _run(env, state, jax.random.PRNGKey(3), 5, params)
    from_q = _run(env, rebuilt, jax.random.PRNGKey(3), 5, params)
    assert np.abs(original[0] - from_q[0]).max() > 1e-4


@pytest.mark.slow
def test_the_time_limit_truncates_and_ant_terminates_when_it_falls():
    env = make_env("brax:reacher")
    params = env.with_time_limit(env.default_params(), 5)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    assert _run(env, state, jax.random.PRNGKey(1), 5, params)[2] == [False] * 4 + [True]
    ant = make_env("brax:ant")
    params = ant.with_time_limit(ant.default_params(), 1000)
    _, state = ant.reset(jax.random.PRNGKey(0), params)
    assert not bool(_step(ant, params)(jax.random.PRNGKey(1), state, jnp.zeros(8)).terminated)
    high = state.pipeline_state.q.at[2].set(1.5)  # the torso above the healthy range [0.2, 1.0]
    fallen = state.replace(pipeline_state=ant._env.pipeline_init(high, state.pipeline_state.qd))
    assert bool(_step(ant, params)(jax.random.PRNGKey(1), fallen, jnp.zeros(8)).terminated)


@pytest.mark.slow
def test_backends_are_part_of_the_id():
    assert env_id_problem("brax:ant") is None
    assert env_id_problem("brax:ant@generalized") is None
    assert "write brax:ant" in env_id_problem("brax:ant@spring")  # one spelling per environment
    assert "unknown brax backend" in env_id_problem("brax:ant@mjx2")
    spring, generalized = make_env("brax:reacher"), make_env("brax:reacher@generalized")
    assert generalized._env.backend == "generalized" and spring._env.backend == "spring"
    # Stored states of one backend do not load into another: their fields differ.
    _, state = spring.reset(jax.random.PRNGKey(0), spring.default_params())
    arrays = spring.state_arrays(jax.tree_util.tree_map(lambda x: x[None], state))
    with pytest.raises(ValueError, match="do not fit brax:reacher@generalized"):
        generalized.stored_states(arrays)


def test_without_the_brax_extra_one_line_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "brax", None)  # what `import brax` meets when it is not installed
    with pytest.raises(EnvironmentSpecError, match=r"pip install 'evagate\[brax\]'") as caught:
        make_env("brax:ant")
    assert "\n" not in caught.value.one_line()
