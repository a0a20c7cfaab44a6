"""Malformed records in a predictor bundle and bad output paths: each is a one-line exit 2 naming
the file and field (or the FAIL the contract names), never a traceback or exit 3."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, suite_variant
from evagate.bundle import load_bundle, make_metadata, save_bundle, with_calibration
from evagate.envs.gridworld import DEPLOY_4X4
from evagate.nets.predictor import LinearPredictor

SAFE = GRIDWORLD / "safe-eval.ckpt"


@pytest.fixture(scope="module")
def shipped():
    return load_bundle(PREDICTOR)


def _with_entries(shipped, tmp_path, change):
    entries = [change(dict(entry)) for entry in shipped.metadata.calibration["policies"]]
    metadata = with_calibration(shipped.metadata, {**shipped.metadata.calibration, "policies": entries})
    return save_bundle(tmp_path / "edited.ckpt", metadata, predictor_params=shipped.predictor_params)


def _gate(cli, tmp_path, predictor, *extra):
    return cli(
        "assess",
        SAFE,
        "--suite",
        suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None),
        "--predictor",
        predictor,
        *extra,
    )


@pytest.mark.parametrize(
    "change, field, words",
    [
        (lambda e: {**e, "assessment_returns": [float("inf"), 1.0, 1.0]}, "assessment_returns.0", "number"),
        (lambda e: {**e, "squared_error": -1.0}, "squared_error", "greater than or equal"),
        (lambda e: {**e, "squared_error": "0.5"}, "squared_error", "valid number"),
        (lambda e: {k: v for k, v in e.items() if k != "squared_error"}, "squared_error", "Field required"),
        (lambda e: {**e, "assessment_returns": [1.0]}, "metadata.calibration.policies", "1 assessment returns"),
    ],
)
def test_a_malformed_calibration_entry_is_bad_input(cli, tmp_path, shipped, change, field, words):
    result = _gate(cli, tmp_path, _with_entries(shipped, tmp_path, change))
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert "edited.ckpt" in result.stderr and field in result.stderr and words in result.stderr, result.stderr


@pytest.mark.parametrize("calibration", [None, "empty"])
def test_no_calibration_policies_fails_with_that_reason(cli, tmp_path, shipped, calibration):
    record = None if calibration is None else {**shipped.metadata.calibration, "policies": []}
    bundle = save_bundle(
        tmp_path / "bare.ckpt", with_calibration(shipped.metadata, record), predictor_params=shipped.predictor_params
    )
    result = _gate(cli, tmp_path, bundle)
    assert result.exit_code == 1 and "holds no calibration policies" in result.stdout, result.output


def _linear_predictor(shipped, tmp_path, name, num_states, params):
    meta = shipped.metadata
    metadata = make_metadata(
        bundle_kind="predictor",
        env=meta.env,
        observation_shape=tuple(meta.observation_shape),
        action_space=DEPLOY_4X4.action_space,
        predictor=LinearPredictor(num_states=num_states),
        predictor_params=params,
        suite=meta.suite,
        calibration=meta.calibration,
    )
    return save_bundle(tmp_path / name, metadata, predictor_params=params)


def test_a_predictor_for_another_number_of_start_states_is_bad_input(cli, tmp_path, shipped):
    bundle = _linear_predictor(shipped, tmp_path, "k5.ckpt", 5, {"w": np.zeros(5, np.float32), "b": np.float32(1.0)})
    result = _gate(cli, tmp_path, bundle)
    assert result.exit_code == 2 and "num_states" in result.stderr and "3 start states" in result.stderr


def test_a_predictor_with_another_layout_is_bad_input(cli, tmp_path, shipped):
    bundle = _linear_predictor(
        shipped, tmp_path, "layout.ckpt", 3, {"weights": np.zeros(3, np.float32), "b": np.float32(1.0)}
    )
    result = _gate(cli, tmp_path, bundle)
    assert result.exit_code == 2 and "do not fit predictor kind 'linear'" in result.stderr, result.output


def _candidate_like_safe(tmp_path, name, policy_params=None, calibration=None):
    """The shipped safe policy, saved again with other parameters or a calibration record of its own."""
    safe = load_bundle(SAFE)
    params = safe.policy_params if policy_params is None else policy_params
    metadata = make_metadata(
        bundle_kind="policy",
        env=safe.metadata.env,
        observation_shape=tuple(safe.metadata.observation_shape),
        action_space=DEPLOY_4X4.action_space,
        policy=safe.policy,
        policy_params=params,
        calibration=calibration,
    )
    return save_bundle(tmp_path / name, metadata, policy_params=params)


@pytest.mark.parametrize("params", [{}, {"w": np.zeros((3, 4), np.float32)}])
def test_a_policy_with_another_kinds_parameters_is_bad_input(cli, tmp_path, params):
    bundle = _candidate_like_safe(tmp_path, "odd.ckpt", policy_params=params)
    result = cli("assess", bundle, "--suite", GRIDWORLD_SUITE)
    assert result.exit_code == 2 and "or config do not fit policy kind 'tabular'" in result.stderr, result.output


def test_outputs_are_checked_before_any_work(cli, tmp_path):
    suite = suite_variant(tmp_path, GRIDWORLD_SUITE)
    before = suite.read_bytes()
    replaced = cli("assess", SAFE, "--suite", suite, "--json", suite)
    assert replaced.exit_code == 2 and "an output never replaces an input" in replaced.stderr
    assert suite.read_bytes() == before
    (tmp_path / "reports").mkdir()
    folder = cli("assess", SAFE, "--suite", suite, "--json", tmp_path / "reports")
    assert folder.exit_code == 2 and "is a folder" in folder.stderr and "PASS" not in folder.stdout
    holding = cli("assess", SAFE, "--suite", suite, "--json", tmp_path)  # the folder holding the suite
    assert holding.exit_code == 2 and "is a folder" in holding.stderr
    report = tmp_path / "gate.json"
    unwritable = cli("assess", SAFE, "--suite", suite, "--json", report, "--junit", tmp_path / "missing" / "gate.xml")
    assert unwritable.exit_code == 2 and "does not exist" in unwritable.stderr
    assert not report.exists()  # nothing written when any output cannot be


def test_a_malformed_fitted_on_record_is_bad_input(cli, tmp_path, shipped):
    metadata = shipped.metadata.model_copy(update={"training": {"fitted_on": ["not-a-hash", 3]}})
    from evagate.bundle import content_sha256

    metadata = metadata.model_copy(update={"content_sha256": content_sha256(metadata)})
    bundle = save_bundle(tmp_path / "fitted.ckpt", metadata, predictor_params=shipped.predictor_params)
    result = _gate(cli, tmp_path, bundle)
    assert result.exit_code == 2 and "metadata.training" in result.stderr and "fitted.ckpt" in result.stderr


def test_a_candidate_whose_own_calibration_record_is_malformed_is_bad_input(cli, tmp_path, shipped):
    """The record never judges the candidate, but `inspect` refuses it: `assess` and `verify` do too."""
    entry = dict(shipped.metadata.calibration["policies"][0])
    entry["squared_error"] = -1.0
    record = {**shipped.metadata.calibration, "policies": [entry]}
    bundle = _candidate_like_safe(tmp_path, "own-record.ckpt", calibration=record)
    for command in (("assess", bundle, "--suite", GRIDWORLD_SUITE), ("inspect", bundle)):
        result = cli(*command)
        assert result.exit_code == 2 and "metadata.calibration.policies.0" in result.stderr, result.output
    verified = cli("verify", bundle, "--suite", GRIDWORLD_SUITE, "--episodes", "2")
    assert verified.exit_code == 2 and "metadata.calibration.policies.0" in verified.stderr, verified.output


@pytest.mark.parametrize("action", [4, -1, 2**31 - 1])
def test_an_action_table_naming_an_action_the_environment_lacks_is_bad_input(cli, tmp_path, action):
    table = np.asarray(load_bundle(SAFE).policy_params["table"]).copy()
    table.flat[1] = action
    bundle = _candidate_like_safe(tmp_path, "outside.ckpt", policy_params={"table": table})
    result = cli("assess", bundle, "--suite", GRIDWORLD_SUITE)
    assert result.exit_code == 2 and f"holds actions from {min(action, 0)} to" in result.stderr, result.output
    assert "takes one of 4" in result.stderr


def test_bundle_metadata_giving_a_key_twice_is_refused(cli, tmp_path):
    import json
    import shutil

    bundle = tmp_path / "twice.ckpt"
    shutil.copytree(SAFE, bundle)
    item = bundle / "metadata" / "metadata"
    text = item.read_text()
    env = json.dumps(json.loads(text)["env"])
    # The first `env` a reader sees names CartPole; Python's parser keeps the last, the gridworld's.
    item.write_text(text.replace('"env":', '"env": {"deployment": "gymnax:CartPole-v1"}, "env":', 1))
    assert env in item.read_text()
    for command in (("assess", bundle, "--suite", GRIDWORLD_SUITE), ("inspect", bundle)):
        result = cli(*command)
        assert result.exit_code == 2 and "gives the key 'env' twice" in result.stderr, result.output


@pytest.mark.parametrize("value", [float("nan"), 4.0, "4", True, None])
def test_a_policy_config_field_of_another_type_is_named(cli, tmp_path, value):
    import json
    import shutil

    from evagate.bundle_metadata import BundleMetadata, content_sha256

    bundle = tmp_path / "config.ckpt"
    shutil.copytree(SAFE, bundle)
    item = bundle / "metadata" / "metadata"
    data = json.loads(item.read_text())
    data["policy"]["config"]["num_actions"] = value
    metadata = BundleMetadata.model_validate(data)
    data["content_sha256"] = content_sha256(metadata)  # as a hostile author would recompute it
    item.write_text(json.dumps(data, allow_nan=True))
    result = cli("assess", bundle, "--suite", GRIDWORLD_SUITE)
    assert result.exit_code == 2 and "metadata.policy.config.num_actions: must be an integer" in result.stderr, (
        result.output
    )
