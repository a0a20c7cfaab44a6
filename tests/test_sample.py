"""`evagate suite sample`: assessment start-states from a base policy's rollouts."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import GRIDWORLD
from evagate.bundle import make_metadata, save_bundle
from evagate.envs.registry import make_env
from evagate.nets.policy import CategoricalMLPPolicy
from evagate.paper.gridworld_policies import G1_POLICIES
from evagate.suite import load_suite


def test_gridworld_samples_are_distinct_live_states_on_the_policy_path(cli, tmp_path):
    out = tmp_path / "g.states.npz"
    result = cli(
        "suite",
        "sample",
        "--env",
        "gridworld:deploy-4x4",
        "--from",
        GRIDWORLD / "safe-train-2.ckpt",
        "--k",
        5,
        "--episodes",
        1,
        "--steps",
        10,
        "--out",
        out,
    )
    assert result.exit_code == 0, result.output
    cells = [tuple(c) for c in np.load(out)["cell"]]
    path = G1_POLICIES["safe-train-2"][0]
    assert len(set(cells)) == 5
    assert set(cells) <= set(path[:-1])  # never the goal: the episode is over there
    again = cli(
        "suite",
        "sample",
        "--env",
        "gridworld:deploy-4x4",
        "--from",
        GRIDWORLD / "safe-train-2.ckpt",
        "--k",
        5,
        "--out",
        out,
    )
    assert again.exit_code == 2 and "already exists" in again.stderr


def test_too_few_live_states_is_bad_input(cli, tmp_path):
    result = cli(
        "suite",
        "sample",
        "--env",
        "gridworld:deploy-4x4",
        "--from",
        GRIDWORLD / "risky.ckpt",
        "--k",
        5,
        "--episodes",
        1,
        "--steps",
        10,
        "--out",
        tmp_path / "r.npz",
    )
    assert result.exit_code == 2 and "only 4 live states" in result.stderr  # risky dies on its 4th move


@pytest.mark.slow
def test_minatar_samples_make_a_valid_suite(cli, tmp_path):
    env = make_env("gymnax:Breakout-MinAtar")
    policy = CategoricalMLPPolicy(observation_shape=env.observation_shape, num_actions=env.action_space.n)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    metadata = make_metadata(
        bundle_kind="policy",
        env={"deployment": env.env_id, "assessment": env.env_id},
        observation_shape=env.observation_shape,
        action_space=env.action_space,
        policy=policy,
        policy_params=params,
    )
    base = save_bundle(tmp_path / "base.ckpt", metadata, policy_params=params)
    result = cli(
        "suite",
        "sample",
        "--env",
        env.env_id,
        "--from",
        base,
        "--k",
        3,
        "--episodes",
        2,
        "--steps",
        10,
        "--out",
        tmp_path / "breakout.states.npz",
    )
    assert result.exit_code == 0, result.output
    suite = tmp_path / "breakout.yaml"
    suite.write_text(
        "name: breakout\ndeployment: {env: gymnax:Breakout-MinAtar, horizon: 200}\n"
        "assessment: {start_states: breakout.states.npz, horizon: 10}\ngate: {threshold: 1.0}\n"
    )
    valid = cli("suite", "validate", suite)
    assert valid.exit_code == 0, valid.output
    assert load_suite(suite).num_start_states == 3
    wrong = cli("suite", "sample", "--env", "gymnax:Freeway-MinAtar", "--from", base, "--out", tmp_path / "f.npz")
    assert wrong.exit_code == 2 and "metadata.observation_shape" in wrong.stderr


@pytest.mark.slow
def test_without_a_base_policy_random_actions_visit_distinct_states(cli, tmp_path):
    """A bootstrap suite's states: no --from, a uniform-random policy is rolled out; same seed, same file."""
    args = ["suite", "sample", "--env", "gymnax:Breakout-MinAtar", "--k", 4, "--episodes", 4, "--steps", 30]
    first = cli(*args, "--out", tmp_path / "a.npz")
    again = cli(*args, "--out", tmp_path / "b.npz")
    other = cli(*args, "--seed", 1, "--out", tmp_path / "c.npz")
    assert first.exit_code == again.exit_code == other.exit_code == 0, first.output
    a, b, c = (np.load(tmp_path / name) for name in ("a.npz", "b.npz", "c.npz"))
    assert all(np.array_equal(a[key], b[key]) for key in a.files)
    assert not all(np.array_equal(a[key], c[key]) for key in a.files)
    # Four different ball positions or times: the states are not all the reset state.
    assert len({tuple(row) for row in a["time"].reshape(4, -1)}) > 1
