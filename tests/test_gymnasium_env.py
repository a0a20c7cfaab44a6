"""envs/gymnasium_env.py and envs/host_rollout.py: gymnasium environments through the adapter, their
stored-state restarts, and gymnax's CartPole against gymnasium's."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from conftest import register_failing_cartpole
from evagate.envs.base import StoredStateError
from evagate.envs.gymnasium_env import GymnasiumEnv, MujocoStateHook, register_state_hook
from evagate.envs.host_rollout import EnvironmentFailure, assessment_returns, deployment_returns, sample_states
from evagate.envs.registry import make_env
from evagate.errors import EnvironmentSpecError
from evagate.nets.policy import UniformRandomPolicy
from evagate.runtime.progress import reporting


def _replay(env: GymnasiumEnv, restart_at: int, steps: int, seed: int):
    """Play seeded random actions; at `restart_at`, capture the state and go on (the reference),
    then restore the capture into a fresh instance reset with another seed and replay the same
    actions. -> (reference transitions, replayed transitions, obs at capture, obs after restore)."""
    original = env.make()
    original.reset(seed=seed)
    original.action_space.seed(seed)
    actions = [original.action_space.sample() for _ in range(restart_at + steps)]
    obs = None
    for action in actions[:restart_at]:
        obs = original.step(action)[0]
    captured = env.hook.capture(original)
    reference = []
    for action in actions[restart_at:]:
        reference.append(original.step(action)[:3])
        if reference[-1][2]:  # terminated: nothing after it is defined
            break
    fresh = env.make()
    fresh.reset(seed=seed + 1000)
    restored_obs = env.hook.restore(fresh, captured)
    replayed = [fresh.step(a)[:3] for a in actions[restart_at : restart_at + len(reference)]]
    return reference, replayed, obs, restored_obs


def _identical(reference, replayed) -> bool:
    return all(
        np.array_equal(r[0], p[0]) and r[1] == p[1] and r[2] == p[2] for r, p in zip(reference, replayed, strict=False)
    )


@pytest.mark.parametrize(
    "name, restart_at",
    [("CartPole-v1", 3), ("Pendulum-v1", 20), ("Ant-v5", 15), ("Reacher-v5", 15), ("HalfCheetah-v5", 15)],
)
def test_stored_state_restarts_reproduce_the_trajectory_exactly(name, restart_at):
    env = make_env(f"gymnasium:{name}")
    for seed in range(2):
        reference, replayed, obs, restored_obs = _replay(env, restart_at, 30, seed)
        assert np.array_equal(obs, restored_obs)
        assert _identical(reference, replayed), f"{name}, seed {seed}"
        assert len(reference) >= 5


def test_mujoco_restart_needs_the_derived_arrays_too():
    """Why the MuJoCo hook stores more than the integration state: restored with mj_setState +
    mj_forward alone, Ant's first reward differs (xpos lags one sub-step behind qpos after a step)."""

    class IntegrationOnly(MujocoStateHook):
        def restore(self, env, state):
            import mujoco

            u = env.unwrapped
            mujoco.mj_setState(u.model, u.data, state["integration_state"], self._spec())
            mujoco.mj_forward(u.model, u.data)
            mujoco.mj_rnePostConstraint(u.model, u.data)
            return u._get_obs()

    register_state_hook("Ant-v5", IntegrationOnly())
    try:
        env = GymnasiumEnv("gymnasium:Ant-v5")
        reference, replayed, _, _ = _replay(env, 10, 5, seed=0)
        assert not _identical(reference, replayed)
        assert 0 < abs(reference[0][1] - replayed[0][1]) < 1e-2
    finally:
        from evagate.envs import gymnasium_env

        gymnasium_env._registered.pop("Ant-v5")


def test_gymnax_and_gymnasium_cartpole_agree_from_the_same_states_and_actions():
    """The sim-to-real example's two worlds: from each stored state of suites/cartpole.states.npz,
    the same open-loop actions give the same rewards and the same termination step in gymnax's
    CartPole (float32, jitted) and gymnasium's (float64, host-side); states agree to 1e-4."""
    from conftest import ROOT
    from evagate.suite import load_suite

    loaded = load_suite(ROOT / "suites" / "cartpole.yaml")
    sim, real = make_env("gymnax:CartPole-v1"), make_env("gymnasium:CartPole-v1")
    params = sim.default_params()
    stored = sim.stored_states(loaded.start_states)
    actions = np.asarray(jax.random.bernoulli(jax.random.PRNGKey(0), 0.5, (loaded.num_start_states, 200)), np.int32)
    step = jax.jit(lambda s, a: sim.step(jax.random.PRNGKey(0), s, a, params))
    lengths = []
    for i in range(loaded.num_start_states):
        state = jax.tree_util.tree_map(lambda leaf: leaf[i], stored)
        _, state = sim.reset_to(state, params)
        vector = np.array([float(state.x), float(state.x_dot), float(state.theta), float(state.theta_dot)])
        env = real.make()
        env.reset(seed=i)
        real_obs = real.hook.restore(env, {"state": vector})
        np.testing.assert_allclose(real_obs, vector, atol=1e-6)
        for t in range(200):
            out = step(state, actions[i, t])
            obs, reward, terminated, truncated, _ = env.step(int(actions[i, t]))
            assert float(out.reward) == reward
            assert bool(out.terminated) == terminated
            np.testing.assert_allclose(np.asarray(out.obs), obs, atol=1e-4)
            state = out.state
            if terminated:
                lengths.append(t + 1)
                break
    assert len(lengths) == loaded.num_start_states  # random actions drop the pole within 200 steps
    assert len(set(lengths)) > 1  # and the states differ, so the agreement is not one trivial case


def test_host_rollouts_are_seeded_and_report_progress():
    env = make_env("gymnasium:CartPole-v1")
    policy = UniformRandomPolicy(2)
    calls = []
    with reporting(lambda description, done, total: calls.append((description, done, total))):
        obs, returns, _ = deployment_returns(env, policy, {}, jax.random.PRNGKey(0), 500, 0.99, 40)
    again = deployment_returns(env, policy, {}, jax.random.PRNGKey(0), 500, 0.99, 40)[1]
    other = deployment_returns(env, policy, {}, jax.random.PRNGKey(1), 500, 0.99, 40)[1]
    assert np.array_equal(returns, again) and not np.array_equal(returns, other)
    assert obs.shape == (40, 4) and np.all(np.abs(obs) <= 0.05)  # CartPole's reset draws from [-0.05, 0.05]
    # A uniform-random policy's discounted return over about 20 steps: between 8 and 40.
    assert 8 < returns.mean() < 40 and returns.std() > 0
    assert calls and calls[-1][1] == calls[-1][2] == 40 * 500
    assert [done for _, done, _ in calls] == sorted(done for _, done, _ in calls)


def test_sampled_states_restart_assessments_from_where_they_were_captured():
    env = make_env("gymnasium:CartPole-v1")
    policy = UniformRandomPolicy(2)
    states = env.stored_states(sample_states(env, policy, {}, jax.random.PRNGKey(0), 4, 3, 30))
    assert states["state"].shape == (4, 4)
    obs, returns, _ = assessment_returns(env, policy, {}, states, jax.random.PRNGKey(2), 10, 1.0, 3)
    np.testing.assert_array_equal(obs, states["state"].astype(np.float32))
    assert returns.shape == (4, 3) and np.all((returns >= 1) & (returns <= 10))


def test_states_that_do_not_fit_and_environments_without_a_hook_are_refused():
    env = make_env("gymnasium:CartPole-v1")
    with pytest.raises(StoredStateError, match=r"field 'state' has shape \[2, 3\]"):
        env.stored_states({"state": np.zeros((2, 3))})
    with pytest.raises(StoredStateError, match="unknown fields"):
        env.stored_states({"state": np.zeros((2, 4)), "velocity": np.zeros((2, 4))})
    assert env.stored_states({"inline": np.zeros((2, 4))})["state"].shape == (2, 4)  # a suite's inline lists
    with pytest.raises(StoredStateError, match="has no state hook.*register_state_hook"):
        make_env("gymnasium:Acrobot-v1").stored_states({"state": np.zeros((1, 4))})
    with pytest.raises(EnvironmentSpecError, match="gymnasium cannot make 'NoSuchEnv-v0'"):
        make_env("gymnasium:NoSuchEnv-v0")
    # An id without its version is made as the newest, and takes that version's hook.
    with pytest.warns(UserWarning, match="latest versioned environment `CartPole-v1`"):
        unversioned = make_env("gymnasium:CartPole").stored_states({"inline": np.zeros((2, 4))})
    assert unversioned["state"].shape == (2, 4)


def test_an_exception_inside_the_environment_is_a_runtime_failure_with_its_message():
    env = make_env(register_failing_cartpole("FlakyCartPole-v0", 5, "lost the robot's encoder"))
    with pytest.raises(EnvironmentFailure, match="raised ConnectionError in step: lost the robot's encoder") as err:
        deployment_returns(env, UniformRandomPolicy(2), {}, jax.random.PRNGKey(0), 50, 0.99, 4)
    assert err.value.exit_code == 3


def test_an_observation_unlike_the_declared_space_is_the_environments_failure():
    """A NaN or wrongly shaped observation, from a step or from a state hook's restore, names the
    environment and where it came from, not the policy that read it later."""
    import gymnasium
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    from evagate.envs.gymnasium_env import BUILTIN_HOOKS, register_state_hook

    class NanAfterTwo(CartPoleEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            self.calls = getattr(self, "calls", 0) + 1
            return (obs * np.nan if self.calls > 2 else obs), reward, terminated, truncated, info

    gymnasium.register("NanObsCartPole-v0", entry_point=NanAfterTwo, max_episode_steps=500)
    register_state_hook("NanObsCartPole-v0", BUILTIN_HOOKS["CartPole-v1"])
    env = make_env("gymnasium:NanObsCartPole-v0")
    with pytest.raises(EnvironmentFailure, match="gave NaN or infinite observations in step") as err:
        deployment_returns(env, UniformRandomPolicy(2), {}, jax.random.PRNGKey(0), 50, 0.99, 2)
    assert err.value.exit_code == 3

    builtin = BUILTIN_HOOKS["CartPole-v1"]

    class WrongShapeRestore:  # a user's hook that returns three of CartPole's four values
        def fields(self, env):
            return builtin.fields(env)

        def capture(self, env):
            return builtin.capture(env)

        def restore(self, env, state):
            builtin.restore(env, state)
            return np.zeros(3)

    gymnasium.register("ShortObsCartPole-v0", entry_point=CartPoleEnv, max_episode_steps=500)
    register_state_hook("ShortObsCartPole-v0", WrongShapeRestore())
    short = make_env("gymnasium:ShortObsCartPole-v0")
    stored = short.stored_states({"inline": np.zeros((1, 4))})
    with pytest.raises(EnvironmentFailure, match=r"shape \[3\] in its state hook's restore; .* is \[4\]"):
        from evagate.envs.host_rollout import assessment_returns

        assessment_returns(short, UniformRandomPolicy(2), {}, stored, jax.random.PRNGKey(0), 5, 1.0, 1)


@dataclasses.dataclass(frozen=True)
class _TorqueOrNaN:
    """No torque while the pendulum is in its upper half (cos theta > 0), NaN in its lower half."""

    kind: str = "test/torque-or-nan"

    def action(self, params, obs, key):
        import jax.numpy as jnp

        return jnp.where(obs[:1] > 0, 0.0, jnp.nan)


def test_an_undefined_continuous_action_is_never_sent_to_the_environment():
    """Episodes that reach the lower half have no return, and the environment, never given the NaN
    torque, is not blamed for what it would have made of it."""
    from evagate.envs.host_rollout import run_episodes
    from evagate.envs.registry import make_env

    env = make_env("gymnasium:Pendulum-v1")
    first, returns, _ = run_episodes(env, _TorqueOrNaN(), {}, jax.random.PRNGKey(0), 3, 0.99, 16, "test")
    undefined = np.isnan(returns)
    assert np.all(undefined[first[:, 0] <= 0]), returns  # their first action is NaN
    high = first[:, 0] > 0.5  # three steps of 0.05 s from here stay in the upper half
    assert high.any() and not undefined[high].any() and np.all(np.isfinite(returns[~undefined])), returns
