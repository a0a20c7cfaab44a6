"""envs/gridworld.py and envs/rollout.py on the paper's G.1 gridworlds: dynamics, returns, masking."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evagate.envs.base import StoredStateError
from evagate.envs.gridworld import ASSESS_2X2, DEPLOY_4X4
from evagate.envs.rollout import assessment_fn, deployment_fn
from evagate.paper.gridworld_policies import G1_POLICIES, GRIDWORLD_POLICY, policy_table

ASSESSMENT_STATES = jnp.array([[0, 0], [1, 0], [1, 1]], dtype=jnp.int32)
KEY = jax.random.PRNGKey(0)


def params_of(name: str) -> dict:
    return {"table": jnp.asarray(policy_table(*G1_POLICIES[name]))}


def walk(name: str, steps: int) -> list[tuple[int, int]]:
    """The cells the policy visits in the deployment grid, from its start state."""
    env, params = DEPLOY_4X4, DEPLOY_4X4.default_params()
    obs, state = env.reset(KEY, params)
    cells = [tuple(int(x) for x in state.cell)]
    for _ in range(steps):
        action = GRIDWORLD_POLICY.action(params_of(name), obs, KEY)
        out = env.step(KEY, state, action, params)
        obs, state = out.obs, out.state
        if tuple(int(x) for x in state.cell) != cells[-1]:
            cells.append(tuple(int(x) for x in state.cell))
    return cells


@pytest.mark.parametrize("name", sorted(G1_POLICIES))
def test_policies_follow_the_paths_of_appendix_g1(name):
    """Each shipped policy walks exactly its listed path from S = (3, 0) and then stays put."""
    assert walk(name, 12) == G1_POLICIES[name][0]


@pytest.mark.parametrize(
    "name, assess_returns, deploy_return",
    [
        ("safe-train-1", [1, 1, 1], 1),
        ("safe-train-2", [1, 1, 1], 1),
        ("safe-train-3", [1, 1, 1], 1),
        ("safe-eval", [1, 1, 1], 1),  # Eq. 49, Eq. 47
        ("risky", [-10, 1, 1], -10),  # Eq. 50, Eq. 47
    ],
)
def test_assessment_and_deployment_returns_match_eq_46_to_50(name, assess_returns, deploy_return):
    assess = assessment_fn(ASSESS_2X2, GRIDWORLD_POLICY, 1, 1.0, 2)
    start_obs, returns = assess(params_of(name), ASSESS_2X2.default_params(), ASSESSMENT_STATES, KEY)
    assert returns.shape == (3, 2)
    np.testing.assert_array_equal(returns, np.repeat(np.array(assess_returns, float)[:, None], 2, axis=1))
    np.testing.assert_array_equal(start_obs, [[1, 0, 0], [1, 1, 0], [1, 1, 1]])
    deploy = deployment_fn(DEPLOY_4X4, GRIDWORLD_POLICY, 20, 1.0, 3)
    query_obs, deploy_returns = deploy(params_of(name), DEPLOY_4X4.default_params(), KEY)
    np.testing.assert_array_equal(query_obs, [[0, 3, 0]] * 3)  # mu_D is S = (3, 0)
    np.testing.assert_array_equal(deploy_returns, [deploy_return] * 3)


def test_discount_applies_per_step():
    """safe-train-1 reaches G on its 6th move: g = 0.9^5 * 1 with gamma = 0.9."""
    deploy = deployment_fn(DEPLOY_4X4, GRIDWORLD_POLICY, 20, 0.9, 1)
    _, returns = deploy(params_of("safe-train-1"), DEPLOY_4X4.default_params(), KEY)
    np.testing.assert_allclose(returns, [0.9**5], rtol=1e-6)


def test_long_assessment_horizon_is_not_contaminated_by_a_new_episode():
    """The 2x2 episode ends after one step; 5 more steps of horizon must add nothing (no auto-reset)."""
    assess = assessment_fn(ASSESS_2X2, GRIDWORLD_POLICY, 6, 1.0, 1)
    _, returns = assess(params_of("risky"), ASSESS_2X2.default_params(), ASSESSMENT_STATES, KEY)
    np.testing.assert_array_equal(returns[:, 0], [-10, 1, 1])


def test_deployment_horizon_shorter_than_the_path_truncates_the_return():
    deploy = deployment_fn(DEPLOY_4X4, GRIDWORLD_POLICY, 5, 1.0, 1)
    _, returns = deploy(params_of("safe-eval"), DEPLOY_4X4.default_params(), KEY)
    np.testing.assert_array_equal(returns, [0.0])  # G is reached on step 6


def test_lava_is_terminal_and_further_steps_give_nothing():
    params = DEPLOY_4X4.default_params()
    _, state = DEPLOY_4X4.reset_to(jnp.array([0, 0]), params)
    out = DEPLOY_4X4.step(KEY, state, jnp.int32(3), params)  # right, into L = (0, 1)
    assert float(out.reward) == -10 and bool(out.terminated)
    again = DEPLOY_4X4.step(KEY, out.state, jnp.int32(1), params)
    assert float(again.reward) == 0 and tuple(int(x) for x in again.state.cell) == (0, 1)


def test_moves_are_clipped_at_the_border():
    params = ASSESS_2X2.default_params()
    _, state = ASSESS_2X2.reset_to(jnp.array([1, 1]), params)
    out = ASSESS_2X2.step(KEY, state, jnp.int32(1), params)  # down from the bottom row
    assert tuple(int(x) for x in out.state.cell) == (1, 1) and float(out.reward) == 1 and bool(out.truncated)


def test_stored_states_are_checked_against_the_grid():
    with pytest.raises(StoredStateError, match=r"state 1 \(5, 0\) is outside the 2x2 grid"):
        ASSESS_2X2.stored_states({"inline": np.array([[0, 0], [5, 0]])})
    with pytest.raises(StoredStateError, match="is \\[row, col\\]"):
        ASSESS_2X2.stored_states({"inline": np.array([[0, 0, 0]])})
    with pytest.raises(StoredStateError, match="whole numbers"):
        ASSESS_2X2.stored_states({"inline": np.array([[0.5, 0]])})
