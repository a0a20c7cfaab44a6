"""The README's continuous-control example: `evagate assess policies/brax/ant-eva.ckpt --suite
suites/ant.yaml`, a verdict and its exit code, flipping with the threshold."""

from __future__ import annotations

import json

import pytest

from conftest import ROOT

pytest.importorskip("brax")

ANT = ROOT / "policies" / "brax" / "ant-eva.ckpt"
ANT_SUITE = ROOT / "suites" / "ant.yaml"


def test_assess_the_shipped_ant_pair_gives_a_verdict_and_its_exit_code(cli, tmp_path):
    report_path = tmp_path / "report.json"
    result = cli("assess", ANT, "--suite", ANT_SUITE, "--json", report_path)
    report = json.loads(report_path.read_text())
    assert result.exit_code == report["exit_code"] == (0 if report["verdict"] == "PASS" else 1), result.output
    assert report["assessment"]["k"] == 5 and report["assessment"]["horizon"] == 25
    # The shipped pair fails, and says why: its own policy's assessment returns lie outside the range
    # of the 16 held-out calibration policies (a 1M-step run whose policies were still changing), and
    # the lower bound is below the threshold (README, "Training (Brax)").
    assert report["verdict"] == "FAIL" and result.exit_code == 1
    assert not report["in_distribution"]["ok"]
    assert any("outside the range the predictor was calibrated on" in reason for reason in report["reasons"])
    # A threshold far above the interval fails on the bound too; the verdict and the exit code agree.
    j_hat = report["estimate"]["j_hat"]
    failed = cli("assess", ANT, "--suite", ANT_SUITE, "--threshold", j_hat + 1e3, "--json", tmp_path / "high.json")
    high = json.loads((tmp_path / "high.json").read_text())
    assert failed.exit_code == 1 and high["verdict"] == "FAIL"
    assert any("< threshold" in reason for reason in high["reasons"])


def test_assess_refuses_an_ant_pair_on_a_reacher_suite(cli):
    result = cli("assess", ANT, "--suite", ROOT / "suites" / "reacher.yaml")
    assert result.exit_code == 2
    assert "ant" in result.output and "Traceback" not in result.output


def test_log_and_ope_on_continuous_actions(cli, tmp_path):
    """`evagate log` records log-densities for Gaussian actions; logged on-policy (eps 0) every
    importance ratio is 1, so PDIS is the logged episodes' mean discounted return."""
    import numpy as np

    reacher, suite = ROOT / "policies" / "brax" / "reacher-eva.ckpt", ROOT / "suites" / "reacher.yaml"
    logged = tmp_path / "logged.npz"
    result = cli("log", reacher, "--suite", suite, "--out", logged, "--episodes", 4)
    assert result.exit_code == 0, result.output
    with np.load(logged, allow_pickle=False) as npz:
        data = {key: npz[key] for key in npz.files}
    assert data["actions"].shape == (4, 1000, 2) and "behaviour_log_probs" in data and "behaviour_probs" not in data
    monte_carlo = float((data["rewards"] * 0.99 ** np.arange(1000)).sum(axis=1).mean())
    report_path = tmp_path / "ope.json"
    result = cli("ope", reacher, "--suite", suite, "--data", logged, "--estimators", "tis,pdis", "--resamples", 20,
                 "--json", report_path)
    assert result.exit_code == 0, result.output
    estimates = {e["estimator"]: e["estimate"] for e in json.loads(report_path.read_text())["estimates"]}
    np.testing.assert_allclose(estimates["pdis"], monte_carlo, rtol=1e-3)
    np.testing.assert_allclose(estimates["tis"], monte_carlo, rtol=1e-3)
