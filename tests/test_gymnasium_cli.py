"""gymnasium environments from the command line: a user's own environment and state hook from an
installed plugin, the refusals, and the sim-to-real example (suites/cartpole-real.yaml) gating end
to end with its exit codes."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import ASSETS, ROOT, register_failing_cartpole, suite_variant

PLUGIN = ASSETS / "drift_plugin"
SIM, REAL = ROOT / "suites" / "cartpole.yaml", ROOT / "suites" / "cartpole-real.yaml"
CARTPOLE = ROOT / "policies" / "cartpole"
PAIR, WEAK = CARTPOLE / "cartpole-eva.ckpt", CARTPOLE / "cartpole-weak.ckpt"  # and cartpole-a2c.ckpt


def _suite(path: Path, deployment: str, assessment: str, states: str, threshold: float = 80.0, **extra) -> Path:
    lines = [
        f"name: {path.stem}",
        "deployment:",
        f"  env: {deployment}",
        f"  horizon: {extra.get('horizon', 500)}",
        "  gamma: 0.99",
        f"  query_states: {extra.get('query_states', 256)}",
        "assessment:",
        f"  env: {assessment}",
        f"  start_states: {states}",
        f"  horizon: {extra.get('assessment_horizon', 25)}",
        "  gamma: 1.0",
        "gate:",
        f"  threshold: {threshold}",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def _tree_digest(path: Path) -> str:
    sha = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        sha.update(str(file.relative_to(path)).encode() + file.read_bytes())
    return sha.hexdigest()


def test_a_users_environment_and_hook_come_from_an_installed_plugin(cli, tmp_path, monkeypatch):
    states = tmp_path / "drift.states.npz"
    missing = cli("suite", "sample", "--env", "gymnasium:Drift-v0", "--k", "3", "--out", states)
    assert missing.exit_code == 2 and "gymnasium cannot make 'Drift-v0'" in missing.stderr
    monkeypatch.syspath_prepend(str(PLUGIN))  # as if `pip install demo-drift-plugin`
    sampled = cli(
        "suite",
        "sample",
        "--env",
        "gymnasium:Drift-v0",
        "--k",
        "3",
        "--episodes",
        "2",
        "--steps",
        "20",
        "--out",
        states,
    )
    assert sampled.exit_code == 0, sampled.stderr
    with np.load(states) as npz:
        assert sorted(npz.files) == ["position", "velocity"] and npz["position"].shape == (3,)
        assert np.all(np.abs(npz["position"]) <= 5.0)
    suite = _suite(tmp_path / "drift.yaml", "gymnasium:Drift-v0", "same", states.name, threshold=-10.0, horizon=100)
    valid = cli("suite", "validate", suite)
    assert valid.exit_code == 0 and "valid suite 'drift' with 3 start states" in valid.stdout


def test_environments_evagate_cannot_use_are_refused_with_what_is_missing(cli, tmp_path):
    states = tmp_path / "acrobot.npz"
    np.savez(states, state=np.zeros((2, 4)))
    no_hook = cli("suite", "validate", _suite(tmp_path / "acrobot.yaml", "gymnasium:Acrobot-v1", "same", states.name))
    assert no_hook.exit_code == 2
    assert "assessment.start_states: gymnasium:Acrobot-v1 has no state hook" in no_hook.stderr
    module = cli("suite", "validate", _suite(tmp_path / "m.yaml", "gymnasium:os:Foo-v0", "same", states.name))
    assert module.exit_code == 2 and "names a module to import" in module.stderr
    train = cli("train", "--suite", REAL, "--out", tmp_path / "run", "--steps", "6400")
    assert train.exit_code == 2
    assert "deployment.env: evagate train needs a jittable environment" in train.stderr
    log = cli("log", PAIR, "--suite", REAL, "--out", tmp_path / "logged.npz")
    assert log.exit_code == 2 and "evagate log needs a jittable environment" in log.stderr


@pytest.mark.slow
def test_the_sim_to_real_gate_decides_on_the_real_system(cli, tmp_path):
    """The shipped pair was trained in gymnax and calibrated on gymnasium's CartPole (the real
    system) with 20 held-out EvA-RL retrains (benchmarks/sim_to_real.py). 20 support no
    order-statistic zeta_hat at 0.96 (24 are needed), so the shipped suite FAILs every candidate and
    says so. Under the t bound its predictor gates candidates on the real suite: a standard A2C
    policy passes; the weak policy fails, and so does the pair's own policy, both because their
    behaviour is unlike every calibration policy's (docs/gymnasium.md, 'Sim-to-real'). The suite pins the pair
    as its predictor, so the pair's own record counts for the pair too."""
    shipped = cli("assess", CARTPOLE / "cartpole-a2c.ckpt", "--suite", REAL, "--predictor", PAIR)
    assert shipped.exit_code == 1 and "needs at least 24 calibration policies" in shipped.stdout
    real_t = suite_variant(tmp_path, REAL, zeta_bound="student-t")
    verdicts = {}
    for name in ("a2c", "weak", "eva"):
        out = tmp_path / f"{name}.json"
        result = cli(
            "assess", CARTPOLE / f"cartpole-{name}.ckpt", "--suite", real_t, "--predictor", PAIR, "--json", out
        )
        verdicts[name] = json.loads(out.read_text())
        assert result.exit_code == verdicts[name]["exit_code"]
    passed, weak, pair = verdicts["a2c"], verdicts["weak"], verdicts["eva"]
    assert passed["verdict"] == "PASS" and passed["estimate"]["method"] == "held-out"
    assert passed["assessment"]["env"] == "gymnax:CartPole-v1" and passed["estimate"]["lower"] >= 40.0
    assert pair["predictor_pin"] == "suite"
    for failed in (weak, pair):
        criteria = {c["name"]: c["passed"] for c in failed["criteria"]}
        assert failed["exit_code"] == 1
        assert criteria == {"threshold": True, "in-distribution": False, "calibration": True}, failed["reasons"]
    # The real system's Monte Carlo truth: the passing policy's lies in its interval and above the
    # threshold, the weak policy's below it.
    truths = {}
    for name in ("a2c", "weak"):
        out = tmp_path / f"verify-{name}.json"
        assert (
            cli(
                "verify",
                CARTPOLE / f"cartpole-{name}.ckpt",
                "--suite",
                real_t,
                "--episodes",
                "64",
                "--predictor",
                PAIR,
                "--json",
                out,
            ).exit_code
            == 0
        )
        truths[name] = json.loads(out.read_text())
    assert truths["a2c"]["covered"] is True and truths["a2c"]["j_mc"] >= 40.0 > truths["weak"]["j_mc"]
    # Tied to the real suite now: on the simulator's suite its predictor does not fit.
    sim = cli("assess", WEAK, "--suite", suite_variant(tmp_path, SIM, predictor=None), "--predictor", PAIR)
    assert sim.exit_code == 2 and "--transfer-from" in sim.stderr


@pytest.mark.slow
def test_calibrate_transfers_a_predictor_only_between_suites_that_differ_in_deployment(cli, tmp_path):
    pair = tmp_path / "pair.ckpt"
    shutil.copytree(PAIR, pair)
    before = _tree_digest(pair)
    # Back to the simulator: the same assessment protocol, another deployment environment.
    refused = cli("calibrate", pair, "--suite", SIM, "--policies", WEAK, "--episodes", "8")
    assert refused.exit_code == 2 and "metadata.suite.protocol_sha256" in refused.stderr
    other = _suite(
        tmp_path / "other.yaml",
        "gymnax:CartPole-v1",
        "same",
        str(ROOT / "suites" / "cartpole.states.npz"),
        assessment_horizon=10,
    )
    mismatch = cli("calibrate", pair, "--suite", other, "--transfer-from", REAL, "--policies", WEAK)
    assert mismatch.exit_code == 2 and "assessment.horizon: differs from" in mismatch.stderr
    appended = cli("calibrate", pair, "--suite", SIM, "--transfer-from", REAL, "--policies", WEAK, "--append")
    assert appended.exit_code == 2 and "--append" in appended.stderr
    assert _tree_digest(pair) == before  # refusals change nothing

    moved = tmp_path / "sim.ckpt"
    done = cli(
        "calibrate",
        pair,
        "--suite",
        SIM,
        "--transfer-from",
        REAL,
        "--policies",
        WEAK,
        "--episodes",
        "8",
        "--out",
        moved,
    )
    assert done.exit_code == 0, done.stderr
    meta = json.loads(cli("inspect", moved, "--json").stdout)
    # 8 deployment start states, each rolled out twice (the default --rollouts-per-state)
    assert meta["suite"]["name"] == "cartpole" and meta["calibration"]["policies"][0]["episodes"] == 16
    assert meta["calibration"]["history"][-1]["from_deployment"] == "gymnasium:CartPole-v1"
    assert cli(
        "assess", WEAK, "--suite", suite_variant(tmp_path, SIM, predictor=None), "--predictor", moved
    ).exit_code in (0, 1)


def test_a_failing_real_system_gives_exit_3_and_leaves_no_output(cli, tmp_path):
    deployment = register_failing_cartpole("DisconnectingCartPole-v0", 20, "robot link lost")
    flaky = _suite(
        tmp_path / "flaky.yaml", deployment, "gymnax:CartPole-v1", str(ROOT / "suites" / "cartpole.states.npz")
    )
    pair = tmp_path / "pair.ckpt"
    shutil.copytree(PAIR, pair)
    before = _tree_digest(pair)
    result = cli("calibrate", pair, "--suite", flaky, "--transfer-from", REAL, "--policies", WEAK, "--episodes", "8")
    assert result.exit_code == 3
    assert (
        "deployment.env: gymnasium:DisconnectingCartPole-v0 raised ConnectionError in step: robot link lost"
        in result.stderr
    )
    assert _tree_digest(pair) == before
    # No plot, no temporary; only the empty lock file that in-place calibrate keeps beside a bundle.
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pair.ckpt.lock", "flaky.yaml", "pair.ckpt"]
    assert (tmp_path / ".pair.ckpt.lock").stat().st_size == 0


def test_verify_says_why_a_pair_tied_to_another_suite_gives_no_prediction(cli, tmp_path):
    """The shipped pair is calibrated for the real system's suite; on the simulator's (unpinned)
    there is no prediction to check, and the command says so instead of leaving it out silently."""
    sim = suite_variant(tmp_path, SIM, predictor=None)
    result = cli("verify", PAIR, "--suite", sim, "--episodes", "4")
    assert result.exit_code == 0, result.output
    assert "own predictor was fitted for another suite's protocol" in result.stderr, result.stderr
    assert "interval covers J" not in result.stdout, result.stdout


def test_a_real_system_whose_rewards_are_nan_names_the_suite_and_its_environment(cli, tmp_path):
    import gymnasium
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    class NaNCartPole(CartPoleEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, float("nan"), terminated, truncated, info

    gymnasium.register("NaNRewardCartPole-v0", entry_point=NaNCartPole, max_episode_steps=500)
    suite = _suite(
        tmp_path / "nan.yaml",
        "gymnasium:NaNRewardCartPole-v0",
        "gymnax:CartPole-v1",
        str(ROOT / "suites" / "cartpole.states.npz"),
    )
    result = cli("verify", CARTPOLE / "cartpole-a2c.ckpt", "--suite", suite, "--episodes", "4")
    assert result.exit_code == 3, result.output
    line = result.stderr.strip().splitlines()[-1]
    assert "nan.yaml: deployment.env: gymnasium:NaNRewardCartPole-v0 gave NaN or infinite rewards" in line, line


@pytest.mark.slow
def test_gymnasium_as_the_assessment_environment(cli, tmp_path):
    """The other direction: assess in gymnasium (from inline start states, filled by CartPole's
    hook), deploy in gymnax. `fit` learns a linear predictor from three policies, and `assess`
    gates with it; the report names gymnasium as the assessment environment. Three policies and
    five weights interpolate: a fresh assessment draw moves J_hat far (weak's J is 27, its J_hat
    here about 70), so the threshold sits between the two policies' J_hat (seeded, reproducible)."""
    with np.load(ROOT / "suites" / "cartpole.states.npz") as npz:
        rows = np.stack([npz["x"], npz["x_dot"], npz["theta"], npz["theta_dot"]], axis=1).tolist()
    suite = tmp_path / "assess-in-gymnasium.yaml"
    suite.write_text(
        "\n".join(
            [
                "name: assess-in-gymnasium",
                "deployment:",
                "  env: gymnax:CartPole-v1",
                "  horizon: 500",
                "  gamma: 0.99",
                "  query_states: 64",
                "assessment:",
                "  env: gymnasium:CartPole-v1",
                f"  start_states: {json.dumps(rows)}",
                "  horizon: 25",
                "  gamma: 1.0",
                "gate:",
                "  threshold: 75.0",
                "  rule: point",
            ]
        )
        + "\n"
    )
    policies = [CARTPOLE / f"cartpole-{name}.ckpt" for name in ("a2c", "weak", "eva")]
    fitted = cli("fit", "--suite", suite, "--policies", *policies, "--out", tmp_path / "linear.ckpt")
    assert fitted.exit_code == 0, fitted.stderr
    for name, expected in (("a2c", 0), ("weak", 1)):
        out = tmp_path / f"{name}.json"
        result = cli(
            "assess",
            CARTPOLE / f"cartpole-{name}.ckpt",
            "--suite",
            suite,
            "--predictor",
            tmp_path / "linear.ckpt",
            "--json",
            out,
        )
        report = json.loads(out.read_text())
        assert result.exit_code == expected and report["assessment"]["env"] == "gymnasium:CartPole-v1"
        assert len(report["assessment"]["returns"]) == 5


def test_a_plugin_that_fails_to_import_is_one_line_naming_its_entry_point(cli, tmp_path, monkeypatch):
    (tmp_path / "broken_plugin.py").write_text("raise RuntimeError('boom')\n")
    info = tmp_path / "broken_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[evagate.state_hooks]\nBroken-v0 = broken_plugin:hook\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    result = cli("suite", "sample", "--env", "gymnasium:Broken-v0", "--out", tmp_path / "s.npz")
    assert result.exit_code == 2
    assert "entry point 'broken_plugin:hook' failed to load: RuntimeError: boom" in result.stderr
    assert not (tmp_path / "s.npz").exists()
