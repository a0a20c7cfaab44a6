"""Same inputs and seed, same bundle: a calibrated predictor's content hash (its pin) depends on
what went in, not on when or from which folder the command ran; and what a record must warn of."""

from __future__ import annotations

import os
import shutil

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR
from evagate.bundle import load_bundle
from evagate.ope.evaluate import ope_warnings
from evagate.report.record import FQERecord


def test_a_calibration_run_twice_from_two_folders_gives_one_bundle(cli, tmp_path, monkeypatch):
    work = tmp_path / "work"
    (work / "policies").mkdir(parents=True)
    for name in ("safe-eval.ckpt", "risky.ckpt"):
        shutil.copytree(GRIDWORLD / name, work / "policies" / name)
    common = ["--suite", GRIDWORLD_SUITE, "--episodes", "2", "--seed", "3"]
    first = cli(
        "calibrate",
        PREDICTOR,
        *common,
        "--policies",
        work / "policies" / "safe-eval.ckpt",
        work / "policies" / "risky.ckpt",
        "--out",
        tmp_path / "first.ckpt",
        "--plot",
        tmp_path / "first.png",
    )
    assert first.exit_code == 0, first.output
    monkeypatch.chdir(work)  # the same policies, named from another folder, a little later
    second = cli(
        "calibrate",
        PREDICTOR,
        *common,
        "--policies",
        os.path.join("policies", "safe-eval.ckpt"),
        os.path.join("policies", "risky.ckpt"),
        "--out",
        tmp_path / "second.ckpt",
        "--plot",
        tmp_path / "second.png",
    )
    assert second.exit_code == 0, second.output
    a, b = load_bundle(tmp_path / "first.ckpt"), load_bundle(tmp_path / "second.ckpt")
    assert a.metadata.calibration["history"], "the shipped record was replaced, so the history holds it"
    assert a.sha256 == b.sha256


def test_refits_that_did_not_converge_are_a_warning():
    settled = FQERecord(backups=200, converged=True, refits=3, refits_converged=3)
    assert not ope_warnings(("fqe", "dr"), 100, 100.0, 100, settled)
    unsettled = settled.model_copy(update={"refits_converged": 2})
    [warning] = ope_warnings(("fqe", "dr"), 100, 100.0, 100, unsettled)
    assert warning.startswith("1 of 3 FQE refits did not converge") and "FQE, DR intervals" in warning


def test_a_truth_needs_two_episodes(cli):
    result = cli("verify", GRIDWORLD / "safe-eval.ckpt", "--suite", GRIDWORLD_SUITE, "--episodes", "1")
    assert result.exit_code == 2 and "--episodes" in result.stderr
