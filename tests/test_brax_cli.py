"""The continuous-control example of docs/training.md ('Shipped Brax pairs'): `evagate assess
policies/brax/ant-eva.ckpt --suite suites/ant.yaml` (and `suites/ant-designed.yaml`), a verdict and
its exit code, flipping with the threshold; a Brax pair refused on another env's suite; `log` and `ope` on continuous actions."""

from __future__ import annotations

import json

import pytest

from conftest import ROOT, pinned, suite_variant

pytest.importorskip("brax")

ANT = ROOT / "policies" / "brax" / "ant-eva.ckpt"
ANT_SUITE = ROOT / "suites" / "ant.yaml"
ANT_DESIGNED = ROOT / "suites" / "ant-designed.yaml"


@pytest.mark.slow
def test_assess_the_shipped_ant_pair_gives_a_verdict_and_its_exit_code(cli, tmp_path):
    """The pair's Monte Carlo J is about 107, above the threshold 0. Judged on the paper's suite by
    its pinned zoo gate it FAILs (exit 1): five 25-step assessments leave that gate's interval some
    ±117 wide. The designed suite's gate PASSes it (exit 0). As its own predictor, on the suite
    without its pin, its calibration is in-run: the suite's lower-bound rule gives it no basis to
    certify (FAIL, exit 1). A suite that opts in to in-run calibration, with the t bound its 16
    snapshots support: its interval's lower end lies below the threshold 0 (docs/training.md,
    "Shipped Brax pairs"): FAIL on the threshold alone; a threshold under the lower end flips it to
    PASS."""
    own = pinned(ANT)
    judged = cli("assess", ANT, "--suite", ANT_SUITE, "--json", tmp_path / "judged.json")
    by_gate = json.loads((tmp_path / "judged.json").read_text())
    assert by_gate["predictor_pin"] == "suite" and by_gate["estimate"]["provenance"] == "zoo"
    assert judged.exit_code == 1 and by_gate["verdict"] == "FAIL", judged.output
    assert by_gate["estimate"]["lower"] < 0.0 < by_gate["estimate"]["j_hat"]  # too wide, not too low
    designed = cli("assess", ANT, "--suite", ANT_DESIGNED, "--json", tmp_path / "designed.json")
    by_design = json.loads((tmp_path / "designed.json").read_text())
    assert designed.exit_code == 0 and by_design["verdict"] == "PASS", designed.output
    assert by_design["estimate"]["provenance"] == "zoo" and by_design["in_distribution"]["ok"]
    unpinned = suite_variant(tmp_path, ANT_SUITE, predictor=None)
    refused = cli("assess", ANT, "--suite", unpinned, *own, "--json", tmp_path / "refused.json")
    assert refused.exit_code == 1 and "no basis for certifying another policy" in refused.stdout
    ANT_OPTED = suite_variant(
        tmp_path, ANT_SUITE, predictor=None, accept_calibration=["in-run"], zeta_bound="student-t"
    )
    report_path = tmp_path / "report.json"
    result = cli("assess", ANT, "--suite", ANT_OPTED, *own, "--json", report_path)
    report = json.loads(report_path.read_text())
    assert report["assessment"]["k"] == 5 and report["assessment"]["horizon"] == 25
    assert report["estimate"]["provenance"] == "in-run" and report["estimate"]["calibration_policies"] == 16
    assert report["in_distribution"]["ok"]
    lower = report["estimate"]["lower"]
    assert report["verdict"] == "FAIL" and result.exit_code == report["exit_code"] == 1, result.output
    assert lower < 0.0 and any("< threshold" in reason for reason in report["reasons"])
    passed = cli("assess", ANT, "--suite", ANT_OPTED, *own, "--threshold", lower - 1.0, "--json", tmp_path / "low.json")
    low = json.loads((tmp_path / "low.json").read_text())
    assert passed.exit_code == low["exit_code"] == 0 and low["verdict"] == "PASS", passed.output
    assert low["estimate"]["lower"] == lower  # the same seed measures the same behaviour


@pytest.mark.slow
def test_assess_refuses_an_ant_pair_on_a_reacher_suite(cli):
    result = cli("assess", ANT, "--suite", ROOT / "suites" / "reacher.yaml")
    assert result.exit_code == 2
    assert "ant" in result.output and "Traceback" not in result.output


@pytest.mark.slow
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
    result = cli(
        "ope",
        reacher,
        "--suite",
        suite,
        "--data",
        logged,
        "--estimators",
        "tis,pdis",
        "--resamples",
        20,
        "--json",
        report_path,
    )
    assert result.exit_code == 0, result.output
    estimates = {e["estimator"]: e["estimate"] for e in json.loads(report_path.read_text())["estimates"]}
    np.testing.assert_allclose(estimates["pdis"], monte_carlo, rtol=1e-3)
    np.testing.assert_allclose(estimates["tis"], monte_carlo, rtol=1e-3)


@pytest.mark.slow
def test_log_off_policy_records_the_mixture_density_and_ope_stays_finite(cli, tmp_path):
    """Logged with eps 0.5 (half the actions uniform on the control box): each step's recorded
    log-density is log[(1 - eps) pi(a|s) + eps / 4 inside the box], recomputed here from the
    policy's Gaussian; over 1000-step episodes the self-normalized estimators stay finite (the
    products of 1000 ratios are formed in log space)."""
    import jax
    import numpy as np
    from scipy.stats import norm

    from evagate.bundle import load_bundle

    reacher, suite = ROOT / "policies" / "brax" / "reacher-eva.ckpt", ROOT / "suites" / "reacher.yaml"
    logged = tmp_path / "logged.npz"
    result = cli("log", reacher, "--suite", suite, "--out", logged, "--episodes", 2, "--epsilon", 0.5)
    assert result.exit_code == 0, result.output
    with np.load(logged, allow_pickle=False) as npz:
        obs, actions, recorded = npz["obs"][:, :50], npz["actions"][:, :50], npz["behaviour_log_probs"][:, :50]
    bundle = load_bundle(reacher)
    mean, log_std, _ = jax.jit(bundle.policy.distribution_and_value)(bundle.policy_params, obs)
    gaussian = norm.pdf(actions, np.asarray(mean, np.float64), np.exp(np.asarray(log_std, np.float64))).prod(-1)
    inside = np.all(np.abs(actions) <= 1.0, axis=-1)
    expected = np.log(0.5 * gaussian + 0.5 * inside / 4.0)
    np.testing.assert_allclose(recorded, expected, rtol=1e-4, atol=1e-4)
    assert 0.2 < inside.mean() < 1.0  # both components were drawn
    report_path = tmp_path / "ope.json"
    result = cli(
        "ope",
        reacher,
        "--suite",
        suite,
        "--data",
        logged,
        "--estimators",
        "wis,wpdis",
        "--resamples",
        20,
        "--json",
        report_path,
    )
    assert result.exit_code == 0, result.output
    estimates = json.loads(report_path.read_text())["estimates"]
    assert all(np.isfinite(e["estimate"]) for e in estimates), estimates
