"""How narrow a gate's interval can be at its assessment's budget: the deployment return's own noise
against the budget, and what the white-box action fingerprint adds, per game, on its designed zoo.

    python benchmarks/gate_limits.py [--games breakout asterix freeway spaceinvaders]

Per game, from `runs/zoo/GAME-designed.zoo` (`evagate zoo remeasure`, as `policies/minatar/README.md`
makes it) and the designed suite `suites/GAME-designed.yaml`:
- the release's J and the per-episode standard deviation of its discounted return: 1024 Monte
  Carlo episodes on `gate_accuracy.py`'s seed for it, so the same J as that report;
- the assessment's budget in deployment episodes (k x M x H_A over the deployment horizon), and the
  RMSE that a Monte Carlo evaluation of that many episodes would have (sd / sqrt(episodes));
- the RMSE that an interval 10% of the release's J wide at 95% needs (0.1 |J| / 1.96, for normal
  errors), and how many Monte Carlo episodes reach it (their share of a 1024-episode evaluation);
- per predictor, fitted on the fit split as `evagate fit --zoo` fits it: its group-cross-validated
  RMSE there, the conformal half-width from the calibration split (the ceil((n + 1) 0.95)-th
  absolute error), and on the test split its RMSE, coverage by that half-width and Spearman's rho.
  Predictors: ridge on the assessment returns (the shipped designed gates), ridge on the returns
  and the raw action fingerprint (`--kind linear --fingerprint`), and the neighbours predictor on
  the returns and fingerprint statistics (`--kind neighbours`, neighbours chosen by
  cross-validation).

No environment step is taken beyond the release's 1024 episodes. Writes
benchmarks/results/gate-limits.md.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

GAMES = ("breakout", "asterix", "freeway", "spaceinvaders")
CONFIDENCE = 0.95
Z95 = 1.959964


def _split(zoo: Path, manifest, split: str):
    from evagate.population.manifest import member_record

    names = manifest.names(split)
    records = [member_record(zoo, manifest, name) for name in names]
    values = np.asarray([manifest.members[name].value for name in names], np.float64)
    groups = [manifest.members[name].group for name in names]
    return records, values, groups


def _features(records, kind: str) -> np.ndarray:
    import jax.numpy as jnp

    from evagate.nets.predictor import fingerprint_summary

    rows = []
    for record in records:
        returns = np.asarray(record.assessment_returns, np.float64)
        if kind == "returns":
            rows.append(returns)
            continue
        prints = np.asarray(record.fingerprint, np.float64)
        if kind == "returns+fingerprint":
            rows.append(np.concatenate([returns, prints.reshape(-1)]))
        else:  # the neighbours predictor's statistics
            rows.append(np.concatenate([returns, np.asarray(fingerprint_summary(jnp.asarray(prints)), np.float64)]))
    return np.stack(rows)


def _linear(fit_x, fit_y, fit_groups):
    from evagate.evaluation.fit import grouped_cv_ridge, ridge_fit

    ridge, cv_mse = grouped_cv_ridge(fit_x, fit_y, fit_groups)
    b, w = ridge_fit(fit_x, fit_y, ridge)
    return (lambda x: b + x @ w), math.sqrt(cv_mse)


def _neighbours(fit_x, fit_y, fit_groups):
    from evagate.evaluation.fit import _neighbour_predictions, grouped_cv_neighbours

    scores = grouped_cv_neighbours(fit_x, fit_y, fit_groups)
    best = min(scores, key=lambda n: (scores[n], n))
    return (lambda x: _neighbour_predictions(fit_x, fit_y, x, best)), math.sqrt(scores[best])


PREDICTORS = {
    "ridge on returns (shipped)": ("returns", _linear),
    "ridge on returns + raw fingerprint": ("returns+fingerprint", _linear),
    "neighbours on returns + fingerprint statistics": ("returns+statistics", _neighbours),
}


def run_game(game: str) -> dict:
    import jax
    from gate_accuracy import release_seed_for
    from scipy.stats import spearmanr

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext, measure_deployment
    from evagate.gate.bounds import order_statistic
    from evagate.population.manifest import check_zoo_fits, read_manifest
    from evagate.suite import load_suite

    zoo = ROOT / "runs" / "zoo" / f"{game}-designed.zoo"
    if not (zoo / "zoo.json").is_file():
        raise SystemExit(f"{zoo}: missing; make it with policies/minatar/README.md's `evagate zoo remeasure` line")
    base = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    designed_loaded = load_suite(ROOT / "suites" / f"{game}-designed.yaml")
    designed = designed_loaded.suite
    horizon = designed.deployment.horizon
    manifest = read_manifest(zoo)
    designed_ctx = SuiteContext.build(designed_loaded)
    check_zoo_fits(manifest, designed_ctx, zoo)  # measured on this very design
    release = load_bundle(ROOT / "policies" / "minatar" / f"{game}-eva.ckpt")
    sample = measure_deployment(release, base, jax.random.PRNGKey(release_seed_for(horizon)), 1024)
    release_j = sample.value
    sd = float(np.std(np.asarray(sample.returns, np.float64), ddof=1))
    a = designed.assessment
    steps = designed_ctx.k * a.rollouts_per_state * a.horizon
    episodes = steps / horizon
    needed = 0.1 * abs(release_j) / Z95
    fit_r, fit_y, fit_g = _split(zoo, manifest, "fit")
    cal_r, cal_y, _ = _split(zoo, manifest, "calibration")
    test_r, test_y, _ = _split(zoo, manifest, "test")
    # The candidates the false-reject target is about: members 10% above the designed suite's threshold.
    threshold = designed.gate.threshold
    good = [r for r, y in zip(fit_r + cal_r, np.r_[fit_y, cal_y], strict=True) if y >= threshold + 0.1 * abs(threshold)]
    candidate_sd = float(np.median([np.std(np.asarray(r.deployment_returns, np.float64), ddof=1) for r in good]))
    rows = []
    for name, (kind, make) in PREDICTORS.items():
        predict, cv_rmse = make(_features(fit_r, kind), fit_y, fit_g)
        half = order_statistic(np.abs(predict(_features(cal_r, kind)) - cal_y), CONFIDENCE)  # as calibrate's
        test_error = predict(_features(test_r, kind)) - test_y
        rows.append(
            {
                "predictor": name,
                "cv_rmse": cv_rmse,
                "half_width": half,
                "test_rmse": float(np.sqrt(np.mean(test_error**2))),
                "coverage": float(np.mean(np.abs(test_error) <= half)),
                "spearman": float(spearmanr(test_error + test_y, test_y)[0]),
            }
        )
        print(f"{game} {name}: cv {cv_rmse:.4f}, half-width {half:.4f}", flush=True)
    return {
        "game": game,
        "release_j": release_j,
        "sd": sd,
        "steps": steps,
        "mc_steps": 1024 * horizon,
        "episodes": episodes,
        "mc_rmse": sd / math.sqrt(episodes),
        "candidate_sd": candidate_sd,
        "candidate_mc_rmse": candidate_sd / math.sqrt(episodes),
        "candidate_needed_episodes": (candidate_sd / needed) ** 2,
        "needed_rmse": needed,
        "needed_episodes": (sd / needed) ** 2,
        "rows": rows,
        "counts": (len(fit_y), len(cal_y), len(test_y)),
    }


def report(results: list[dict], command: str) -> str:
    lines = [
        "# How narrow a gate's interval can be at its assessment's budget",
        "",
        f"Command: `{command}`",
        "",
        "Per game: the RMSE an interval 10% of the release's J wide at 95% needs (0.1 |J| / 1.96); the designed "
        "suite's assessment budget in deployment episodes' worth of steps; the per-episode standard deviation "
        "of the discounted deployment return, of the release (`policies/minatar/GAME-eva.ckpt`, 1024 episodes, "
        "the same J as gate-accuracy.md) and the median over the zoo's fit and calibration members 10% above "
        "the suite's threshold (the candidates the false-reject target is about); the RMSE a Monte Carlo "
        "evaluation of the assessment's cost would have (sd / sqrt(episodes)); and the Monte Carlo episodes "
        "that would reach the needed RMSE, with their share of a 1024-episode evaluation.",
        "",
        "| game | release J | RMSE for a 10% half-width | assessment steps | episodes' worth "
        "| per-episode sd: release / candidates | same-cost Monte Carlo RMSE: release / candidates "
        "| Monte Carlo episodes for the needed RMSE: release / candidates |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for res in results:
        lines.append(
            f"| {res['game']} | {res['release_j']:.3f} | {res['needed_rmse']:.3f} | {res['steps']:,} "
            f"| {res['episodes']:.0f} | {res['sd']:.3f} / {res['candidate_sd']:.3f} "
            f"| {res['mc_rmse']:.3f} / {res['candidate_mc_rmse']:.3f} "
            f"| {res['needed_episodes']:.0f} ({res['needed_episodes'] / 1024:.1%}) / "
            f"{res['candidate_needed_episodes']:.0f} ({res['candidate_needed_episodes'] / 1024:.1%}) |"
        )
    lines += [
        "",
        "Per predictor on the designed zoo: fitted on the fit split, its group-cross-validated RMSE there; the "
        "conformal 95% half-width from the calibration split; on the test split (held-out training runs) its "
        "RMSE, the share of candidates that half-width covers, and Spearman's rho. Fingerprints are the "
        "policies' action probabilities at the assessment start states (white-box, no environment step). The "
        "test rows use the zoo's one measurement of each candidate; gate-accuracy.md gates each on a draw of "
        "its own.",
        "",
        "| game | predictor | fit-split CV RMSE | half-width | / release J | test RMSE | test coverage | test Spearman |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for res in results:
        for row in res["rows"]:
            lines.append(
                f"| {res['game']} | {row['predictor']} | {row['cv_rmse']:.4f} | {row['half_width']:.4f} "
                f"| {row['half_width'] / abs(res['release_j']):.2f} | {row['test_rmse']:.4f} | {row['coverage']:.2f} "
                f"| {row['spearman']:.2f} |"
            )
    lines += ["", "Zoo sizes (fit, calibration, test): " + ", ".join(f"{r['game']} {r['counts']}" for r in results), ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--games", nargs="+", default=list(GAMES), choices=GAMES)
    args = parser.parse_args()
    results = [run_game(game) for game in args.games]
    command = "python benchmarks/gate_limits.py" + (
        "" if tuple(args.games) == GAMES else " --games " + " ".join(args.games)
    )
    write_text(RESULTS / "gate-limits.md", report(results, command))
    print(f"wrote {RESULTS / 'gate-limits.md'}")


if __name__ == "__main__":
    main()
