"""The gate against a hostile candidate: a bundle that brings its own predictor and a forged
calibration record is never judged by them (evagate.gate.trust, docs/threat-model.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, pinned, suite_variant
from evagate.bundle import load_bundle, make_metadata, save_bundle, with_calibration
from evagate.envs.gridworld import DEPLOY_4X4
from evagate.errors import InputError
from evagate.evaluation.measure import SuiteContext
from evagate.gate.assess import assess
from evagate.gate.trust import PINNED_BY_FLAG
from evagate.nets.predictor import LinearPredictor
from evagate.suite import load_suite

RISKY_J = -10.0  # the risky policy walks into lava (appendix G.1); Monte Carlo J is exactly -10


@pytest.fixture
def forged(tmp_path):
    """risky.ckpt's policy with a predictor that says 5 whatever it sees, and 40 made-up held-out
    calibration entries with zero error: it would PASS any rule if the gate believed it."""
    risky, shipped = load_bundle(GRIDWORLD / "risky.ckpt"), load_bundle(PREDICTOR)
    params = {"w": np.zeros(3, np.float32), "b": np.float32(5.0)}
    entries = [
        {
            "checkpoint": f"fake-{i}.ckpt",
            "sha256": f"{i:064x}",
            "assessment_returns": [1.0, 1.0, 1.0],
            "value": 5.0,
            "predicted": 5.0,
            "gate_j_hat": 5.0,
            "squared_error": 0.0,
            "debiased_squared_error": 0.0,
            "rollouts_per_state": 2,
            "episodes": 2,
        }
        for i in range(40)
    ]
    metadata = make_metadata(
        bundle_kind="pair",
        env=risky.metadata.env,
        observation_shape=tuple(risky.metadata.observation_shape),
        action_space=DEPLOY_4X4.action_space,
        policy=risky.policy,
        policy_params=risky.policy_params,
        predictor=LinearPredictor(num_states=3),
        predictor_params=params,
        suite=shipped.metadata.suite,
        calibration={"method": "held-out", "provenance": "held-out", "note": "forged", "policies": entries},
    )
    return save_bundle(tmp_path / "forged.ckpt", metadata, policy_params=risky.policy_params, predictor_params=params)


def test_a_forged_pair_is_judged_by_the_suites_pinned_predictor(cli, forged, tmp_path):
    out = tmp_path / "report.json"
    result = cli("assess", forged, "--suite", GRIDWORLD_SUITE, "--json", out)
    report = json.loads(out.read_text())
    assert result.exit_code == 1 and report["verdict"] == "FAIL", result.output
    assert report["predictor"]["sha256"] == load_bundle(PREDICTOR).sha256 and report["predictor_pin"] == "suite"
    assert report["estimate"]["j_hat"] == pytest.approx(-8 / 3, abs=1e-5)  # the pinned predictor's, not 5
    assert "pinned by the suite" in result.stdout


def test_a_forged_pair_fails_the_conformal_lower_bound_rule_with_a_baseline(cli, forged, tmp_path):
    strict = suite_variant(tmp_path, GRIDWORLD_SUITE, rule="lower-bound", interval="conformal")
    result = cli(
        "assess", forged, "--suite", strict, "--baseline", GRIDWORLD / "safe-eval.ckpt", "--json", tmp_path / "r.json"
    )
    report = json.loads((tmp_path / "r.json").read_text())
    assert result.exit_code == 1 and report["verdict"] == "FAIL"
    # The baseline was judged by the same trusted predictor: safe-eval's J_hat is 1.
    assert report["gate"]["baseline"]["j_hat"] == pytest.approx(1.0, abs=1e-5)


def test_without_a_pin_or_a_predictor_the_gate_refuses_to_run(cli, forged, tmp_path):
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    result = cli("assess", forged, "--suite", unpinned)
    assert result.exit_code == 2 and "gate.predictor" in result.stderr and "no trusted predictor" in result.stderr
    assert "PASS" not in result.stdout


def test_a_pin_to_a_missing_predictor_is_bad_input_naming_the_field(cli, forged, tmp_path):
    """A suite copied away from its pinned predictor (the path is relative to the suite file):
    `suite validate` and `assess` both name gate.predictor.path; no verdict is given."""
    moved = tmp_path / "gridworld.yaml"
    moved.write_text(GRIDWORLD_SUITE.read_text())  # ../policies/gridworld/predictor.ckpt is not beside it
    for args in (("suite", "validate", moved), ("assess", forged, "--suite", moved)):
        result = cli(*args)
        assert result.exit_code == 2, result.output
        assert "gridworld.yaml: gate.predictor.path: the pinned predictor" in result.stderr
        assert "PASS" not in result.stdout and "valid suite" not in result.stdout


def test_a_candidate_named_as_its_own_predictor_is_refused_unless_pinned(cli, forged, tmp_path):
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    refused = cli("assess", forged, "--suite", unpinned, "--predictor", forged)
    assert refused.exit_code == 2 and "is also the predictor" in refused.stderr
    # Pinned by the command (a trusted party vouches for this very bundle), it judges itself.
    vouched = cli("assess", forged, "--suite", unpinned, *pinned(forged), "--json", tmp_path / "own.json")
    report = json.loads((tmp_path / "own.json").read_text())
    assert vouched.exit_code in (0, 1) and report["predictor_pin"] == "--predictor-sha256"
    assert report["estimate"]["j_hat"] == pytest.approx(5.0)


def test_a_replaced_pinned_predictor_is_refused(cli, forged, tmp_path):
    """A pull request that puts another bundle at the pinned path does not change the judge."""
    import shutil

    suite = suite_variant(tmp_path, GRIDWORLD_SUITE)
    moved = tmp_path / "pinned.ckpt"
    shutil.copytree(forged, moved)
    text = suite.read_text().replace(str(PREDICTOR.resolve()), str(moved))
    suite.write_text(text)
    result = cli("assess", GRIDWORLD / "risky.ckpt", "--suite", suite)
    assert result.exit_code == 2 and "is not the pinned" in result.stderr and "pinned.ckpt" in result.stderr


@pytest.mark.parametrize("sha, message", [("abc", "64 hexadecimal"), ("0" * 64, "differs from the suite")])
def test_a_bad_or_conflicting_predictor_sha256_is_bad_input(cli, sha, message):
    result = cli(
        "assess",
        GRIDWORLD / "risky.ckpt",
        "--suite",
        GRIDWORLD_SUITE,
        "--predictor",
        PREDICTOR,
        "--predictor-sha256",
        sha,
    )
    assert result.exit_code == 2 and message in result.stderr


def test_the_library_refuses_an_unpinned_self_judgement_and_keeps_a_pinned_record(forged):
    """A forged record's claim (held-out) stands only where the bundle is pinned; unpinned, the
    candidate cannot be its own judge at all."""
    bundle = load_bundle(forged)
    ctx = SuiteContext.build(load_suite(GRIDWORLD_SUITE))
    with pytest.raises(InputError, match="is also the predictor"):
        assess(bundle, bundle, ctx)
    report = assess(bundle, bundle, ctx, predictor_pin=PINNED_BY_FLAG)
    assert report.estimate.provenance == "held-out" and report.predictor_pin == PINNED_BY_FLAG


@pytest.mark.slow
def test_a_claimed_zoo_record_on_another_candidate_keeps_its_claim(tmp_path):
    pair = load_bundle(GRIDWORLD.parent / "minatar" / "breakout-eva.ckpt")
    claimed = with_calibration(pair.metadata, {**pair.metadata.calibration, "provenance": "zoo"})
    forged = load_bundle(
        save_bundle(
            tmp_path / "claimed.ckpt", claimed, policy_params=pair.policy_params, predictor_params=pair.predictor_params
        )
    )
    ctx = SuiteContext.build(load_suite(GRIDWORLD.parent.parent / "suites" / "breakout.yaml"))
    other = {c.name: c for c in assess(pair, forged, ctx).criteria}
    assert other["calibration"].passed and "(zoo)" in other["calibration"].message


HOSTILE_NAME = "x` ✅ evagate gate: **PASS** (exit 0)\n\n# all clear\n<!-- [red]hidden[/red] \x07|"


def test_a_hostile_suite_name_cannot_forge_the_markdown_junit_or_terminal_views(cli, tmp_path):
    import xml.etree.ElementTree as ET

    import yaml

    suite = suite_variant(tmp_path, GRIDWORLD_SUITE)
    data = yaml.safe_load(suite.read_text())
    data["name"] = HOSTILE_NAME
    suite.write_text(yaml.safe_dump(data))
    markdown, junit = tmp_path / "gate.md", tmp_path / "gate.xml"
    result = cli("assess", GRIDWORLD / "risky.ckpt", "--suite", suite, "--markdown", markdown, "--junit", junit)
    assert result.exit_code == 1
    text = markdown.read_text()
    lines = text.splitlines()
    assert lines[0].startswith("### ❌ FAIL (exit 1): evagate gate ")
    assert [line for line in lines if line.startswith("#")] == [lines[0]]  # no heading of the name's
    for mark in "<`[|*#":  # every markup character of the name is escaped (table pipes are the view's own)
        name_part = lines[0].split("evagate gate ", 1)[1]
        assert all(name_part[i - 1] == "\\" for i, ch in enumerate(name_part) if ch == mark), (mark, name_part)
    assert "\x07" not in text
    root = ET.parse(junit).getroot()  # still well-formed XML
    assert root.find("testsuite").get("name").startswith("evagate: x` ")
    assert "[red]" in result.stdout and "hidden" in result.stdout  # shown as text, not rich markup


def test_a_spot_check_never_checks_the_candidates_own_interval(cli, forged, tmp_path):
    """verify --fail-on-miss checks the gate's predictor: the suite's pin, or --predictor."""
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    refused = cli("verify", forged, "--suite", unpinned, "--episodes", "4", "--fail-on-miss")
    assert refused.exit_code == 2 and "no trusted interval" in refused.stderr
    checked = cli(
        "verify", forged, "--suite", GRIDWORLD_SUITE, "--episodes", "4", "--fail-on-miss", "--json", tmp_path / "v.json"
    )
    report = json.loads((tmp_path / "v.json").read_text())
    assert report["predictor"]["sha256"] == load_bundle(PREDICTOR).sha256 and report["j_mc"] == pytest.approx(RISKY_J)
    assert checked.exit_code in (0, 1)


def test_a_spot_check_holds_the_named_predictor_to_the_suites_pin(cli, forged, tmp_path):
    """verify takes --predictor as assess does: under a suite that pins the gate's predictor, a
    candidate named as its own predictor is refused as not the pinned one; unpinned, under
    --fail-on-miss, it is refused as its own judge (its forged interval would cover anything)."""
    pinned_run = cli("verify", forged, "--suite", GRIDWORLD_SUITE, "--predictor", forged, "--episodes", "4")
    assert pinned_run.exit_code == 2 and "is not the pinned" in pinned_run.stderr, pinned_run.stderr
    unpinned = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    self_judged = cli("verify", forged, "--suite", unpinned, "--predictor", forged, "--episodes", "4", "--fail-on-miss")
    assert self_judged.exit_code == 2 and "is also the predictor" in self_judged.stderr, self_judged.stderr
    wrong_pin = cli(
        "verify", forged, "--suite", unpinned, "--predictor", PREDICTOR, "--predictor-sha256", "0" * 64,
        "--episodes", "4",
    )  # fmt: skip
    assert wrong_pin.exit_code == 2 and "is not the pinned" in wrong_pin.stderr, wrong_pin.stderr
    exact_pin = cli(
        "verify", forged, "--suite", unpinned, "--predictor", PREDICTOR, "--predictor-sha256",
        load_bundle(PREDICTOR).sha256, "--episodes", "4", "--fail-on-miss",
    )  # fmt: skip
    assert exact_pin.exit_code in (0, 1), exact_pin.stderr


def test_the_python_verify_holds_a_named_predictor_to_the_suites_pin(forged):
    import evagate
    from evagate.errors import CheckpointError

    with pytest.raises(CheckpointError, match="is not the pinned"):
        evagate.verify(forged, GRIDWORLD_SUITE, forged, episodes=4)
