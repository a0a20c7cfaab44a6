"""The shipped MinAtar predictor-policy pairs (policies/minatar/) gate with their own predictor
where a suite accepts their in-run calibration.

Each bundle's README row holds the Monte Carlo J the grid measured for it (64 start states x 256
rollouts); a fresh assessment through the CLI must predict that value, and the verdict must follow
the suite's rule and flip when the threshold crosses the interval.
"""

from __future__ import annotations

import json
import re

import pytest

from conftest import ROOT, pinned, suite_variant

MINATAR = ROOT / "policies" / "minatar"


def shipped_rows() -> list[tuple[str, float, float]]:
    """(bundle name, J by Monte Carlo, predictor MAE) for every row of policies/minatar/README.md."""
    rows = []
    for line in (MINATAR / "README.md").read_text().splitlines():
        match = re.match(r"\| (\S+\.ckpt) \| [\d.]+ \| [\d.]+ \| [\d.]+ \| ([-\d.]+) \| [-\d.]+ \| ([\d.]+) \|", line)
        if match:
            rows.append((match[1], float(match[2]), float(match[3])))
    return rows


def test_every_game_ships_an_eva_pair_and_an_a2c_baseline():
    names = {name for name, _, _ in shipped_rows()}
    pairs = {path.name for path in MINATAR.glob("*.ckpt") if not path.name.endswith("-gate.ckpt")}
    assert pairs == names
    assert {"breakout-eva.ckpt", "breakout-a2c.ckpt"} <= names


@pytest.mark.parametrize("name, j_true, mae", shipped_rows())
@pytest.mark.slow
def test_shipped_pair_predicts_its_monte_carlo_value(cli, tmp_path, name, j_true, mae):
    suite = ROOT / "suites" / f"{name.split('-')[0]}.yaml"
    out = tmp_path / "report.json"
    # A pair's own calibration is in-run: no basis to certify under the shipped suite. Opted in
    # (with the t bound its 16 snapshots support), it gates its own policy, the paper's setting.
    own = pinned(MINATAR / name)
    refused = cli("assess", MINATAR / name, "--suite", suite_variant(tmp_path, suite, predictor=None), *own)
    assert refused.exit_code == 1 and "no basis for certifying another policy" in refused.stdout
    suite = suite_variant(tmp_path, suite, predictor=None, accept_calibration=["in-run"], zeta_bound="student-t")
    result = cli("assess", MINATAR / name, "--suite", suite, *own, "--json", out)
    assert result.exit_code in (0, 1), result.output
    report = json.loads(out.read_text())
    j_hat, lower = report["estimate"]["j_hat"], report["estimate"]["lower"]
    # A fresh assessment (other keys than the grid's) predicts the grid's Monte Carlo J.
    assert abs(j_hat - j_true) <= 0.1 + 0.1 * abs(j_true), (j_hat, j_true)
    assert report["in_distribution"]["ok"]
    threshold = report["gate"]["threshold"]
    assert (result.exit_code == 0) == (lower >= threshold) == (report["verdict"] == "PASS")
    # The verdict flips as the threshold crosses the interval's lower end.
    below = cli("assess", MINATAR / name, "--suite", suite, *own, "--threshold", f"{lower - 0.05:.6f}")
    above = cli("assess", MINATAR / name, "--suite", suite, *own, "--threshold", f"{lower + 0.05:.6f}")
    assert (below.exit_code, above.exit_code) == (0, 1), (below.output, above.output)
