"""Continuous control at a CPU budget: the paper's Tables 1 and 2 on Brax.

    python benchmarks/continuous_control.py grid [--steps 1000000] [--seeds 3] [--envs reacher,ant,halfcheetah]
    python benchmarks/continuous_control.py report
    python benchmarks/continuous_control.py ship          # seed 0 of reacher and ant, retrained -> policies/brax/
    python benchmarks/continuous_control.py fqe-convergence  # FQE refitted on the cells still on disk
    python benchmarks/continuous_control.py grid --quick  # 60k steps, 1 seed: the whole pipeline in minutes
    python benchmarks/continuous_control.py grid --envs reacher --seeds 1 --set buffer_policies=32  # an ablation

A cell is one (env, seed) run of `evagate train`'s beta sweep, beta in {0, 5e-4} vmapped together
(the paper's D.2 coefficients; common random numbers: both betas share the seed's key), on the
CPU defaults of `evagate train` for Brax (256 envs x 10 steps, LR 3e-3, returns paired with the
Xi_A of the policy at their discount centre; docs/training.md). The first grid, with returns paired at the
episode's end, is kept in `benchmarks/results/brax-end-pairing.md`. It checkpoints
while it trains and writes result.json when evaluated, so the same command resumes after a kill;
a finished grid cell is also copied to benchmarks/results/brax-cells/ (committed), so a fresh
checkout skips it. An ablation (another --steps, or --set) has its own cells, copied to
brax-cells/TAGS/, and its own report, brax-TAGS.md (TAGS: e.g. steps=20000000).
The grid is 5M steps per policy (the 1M grid is `brax-1m.md`).
Order: seed 0 of every env first (the shipped bundles), then the others.

Each policy of a cell is evaluated against the Monte Carlo truth:
- J: the mean discounted return (gamma 0.99, 1000 steps) of 512 deployment episodes from mu_D
  (32 start states x 16 rollouts); V(s_D) of each of the 32 states is the mean of its 16.
- predictor (EvA-RL, beta 5e-4, and beta 0's own co-learned predictor): J_hat from a fresh
  assessment of the final policy, |J_hat - J|, and the per-state MAE |psi(s_D) - V(s_D)|.
- OPE (FQE, PDIS, DR; TIS is excluded at T = 1000, as in the paper): on as many logged episodes as
  the predictor's buffer held at the end of training (section 4.1 (2): "the same amount of data"),
  at most 512, logged by the evaluated policy mixed with eps = 0.1 uniform actions on [-1, 1]^A.
Table 1: |J_est - J| of OPE on the standard-RL (beta 0) policies against the EvA-RL predictor's
on the EvA-RL policies, mean ± standard error over seeds, and their ratio. Table 2: EvA-RL's final
return normalized by standard A2C's (the last 20 updates' training episodes, as MinAtar's report).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
import minatar  # noqa: E402  (rollouts and predictions, buffer sizes)
from _common import RESULTS, ROOT, finished_cells, fqe_convergence_line, git_commit, mean_se, write_text  # noqa: E402

RUNS = ROOT / "runs" / "benchmarks" / "brax"
CELL_RESULTS = RESULTS / "brax-cells"  # committed copies of the grid's finished cells' result.json
ENVS = ("reacher", "ant", "halfcheetah")
BETAS = (0.0, 5e-4)
QUERY_STATES, MC_ROLLOUTS = 32, 16
OPE_ESTIMATORS = ("fqe", "pdis", "dr")
EPSILON = 0.1
LAST_UPDATES = 20
# predictor MAE / best OPE MAE (Table 1; HalfCheetah's best is PDIS, 3.46 / 3.31)
PAPER_RATIOS = {"halfcheetah": 1.05, "reacher": 0.40, "ant": 0.27}
QUICK = {"steps": 60_000, "seeds": 1}
# Ant falls often, so its buffer holds up to 128 policies x 64 episodes; 8192 logged episodes padded
# to 1000 steps (and FQE's 4 candidate actions per step) held 21% of memory for minutes. OPE gets at most
# this many whole trajectories, still far more transitions than the predictor's pairs.
MAX_LOGGED_EPISODES = 512


GRID_STEPS = 5_000_000  # the grid of brax.md; another --steps is an ablation with its own cells


def ablation_tags(steps: int, overrides: dict | None, quick: bool = False) -> dict:
    """What sets an ablation's cells apart from the grid's: its TrainConfig overrides and its budget."""
    return {**(overrides or {}), **({"steps": steps} if steps != GRID_STEPS and not quick else {})}


def tag_label(tags: dict) -> str:
    """`{"steps": 20000000}` -> "steps=20000000": the name of an ablation's cells and its report."""
    return ",".join(f"{k}={v}" for k, v in sorted(tags.items()))


def cell_dir(env: str, seed: int, quick: bool = False, tags: dict | None = None) -> Path:
    runs = RUNS.with_name(f"brax-{tag_label(tags)}") if tags else RUNS
    return runs / f"{'quick-' if quick else ''}{env}-s{seed}"


def committed_cells(tags: dict | None = None) -> Path:
    """Where finished cells are copied (committed): the grid's in brax-cells/, an ablation's in a
    subfolder named by its tags."""
    return CELL_RESULTS / tag_label(tags) if tags else CELL_RESULTS


def parse_overrides(pairs: list[str]) -> dict:
    """`--set buffer_policies=32` -> {"buffer_policies": 32}: an ablation of one TrainConfig field,
    typed as the field's default, in its own directory of cells (not in brax.md)."""
    from dataclasses import fields

    from evagate.train.config import TrainConfig

    defaults = {f.name: f.default for f in fields(TrainConfig)}
    overrides = {}
    for pair in pairs:
        name, _, text = pair.partition("=")
        if name not in defaults or not text:
            raise ValueError(f"--set {pair}: expected FIELD=VALUE with a TrainConfig field")
        kind = type(defaults[name])
        try:
            overrides[name] = (text.lower() in ("1", "true")) if kind is bool else kind(text)
        except ValueError:
            raise ValueError(f"--set {pair}: {text!r} is not a {kind.__name__}") from None
    return overrides


def _final_return(rows: list[dict], beta: float) -> float:
    tail = [r for r in rows if r["beta"] == beta][-LAST_UPDATES:]
    finished = sum(r["episodes"] for r in tail)
    return sum(r["episodic_return"] * r["episodes"] for r in tail) / max(finished, 1)


def _evaluation_keys(key):
    """(reset, rollout, logging) keys of one policy's evaluation; `key` itself drives its assessment."""
    import jax

    return jax.random.split(jax.random.fold_in(key, 1), 3)


def truth_and_prediction(bundle, ctx, key):
    """A fresh assessment of the bundle's policy, its Monte Carlo returns `[states, rollouts]` and its
    own predictor's V_hat of those states `[states]`."""
    from evagate.evaluation.measure import measure_behaviour

    behaviour = measure_behaviour(bundle, ctx, key)
    reset_key, rollout_key, _ = _evaluation_keys(key)
    returns, predicted = minatar.rollouts_and_predictions(
        bundle, ctx, behaviour, reset_key, rollout_key, QUERY_STATES, MC_ROLLOUTS
    )
    return behaviour, returns, predicted


def logged_ope(bundle, ctx, key, logged_episodes: int, estimators: tuple[str, ...]):
    """OPE of the bundle's policy on `logged_episodes` episodes it logs with eps = EPSILON uniform
    actions, from the evaluation key `key` -> (estimates, how FQE's fit ended)."""
    import jax

    from evagate.ope.collect import log_behaviour
    from evagate.ope.evaluate import point_estimates_and_convergence, prepare

    log_key = _evaluation_keys(key)[2]
    horizon = ctx.loaded.suite.deployment.horizon
    data = log_behaviour(
        ctx.deployment, bundle.policy, bundle.policy_params, log_key, logged_episodes, horizon, EPSILON
    )
    estimates, fqe = point_estimates_and_convergence(
        prepare(bundle, ctx, data), estimators, jax.random.fold_in(log_key, 1)
    )
    assert fqe is not None  # FQE is among the estimators
    return estimates, fqe


def evaluate_policy(bundle, ctx, key, logged_episodes: int) -> dict:
    """Monte Carlo truth, the bundle's own predictor and OPE for one final policy."""
    import numpy as np

    behaviour, returns, predicted = truth_and_prediction(bundle, ctx, key)
    truth = returns.mean(axis=1)
    started = time.perf_counter()
    estimates, fqe = logged_ope(bundle, ctx, key, logged_episodes, OPE_ESTIMATORS)
    j_true = float(truth.mean())
    return {
        "j_true": j_true,
        "j_true_se": float(returns.std() / np.sqrt(returns.size)),
        "j_hat": float(predicted.mean()),
        "predictor_error": abs(float(predicted.mean()) - j_true),
        "predictor_mae": float(np.mean(np.abs(predicted - truth))),
        "ope": estimates,
        "ope_errors": {name: abs(value - j_true) for name, value in estimates.items()},
        "ope_episodes": logged_episodes,
        "fqe_backups": fqe.backups,
        "fqe_converged": fqe.converged,
        "ope_s": time.perf_counter() - started,
        "assessment_returns": np.asarray(behaviour.returns).mean(axis=1).tolist(),
    }


def train_cell(env_name: str, seed: int, steps: int, out: Path, overrides: dict | None = None):
    """Train (or resume) one (env, seed) beta sweep in `out` -> (spec, ctx, bundles, rows, steps/s)."""
    from evagate.evaluation.measure import SuiteContext
    from evagate.suite import load_suite
    from evagate.train.driver import TrainSpec, config_for_suite, run_training

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{env_name}.yaml"))
    spec = TrainSpec(
        config=config_for_suite(ctx, total_timesteps=steps, beta=max(BETAS), **(overrides or {})),
        seed=seed,
        checkpoint_every=25,
        betas=BETAS,
    )
    started = time.perf_counter()
    resumed_at = minatar._updates_done(out)
    bundles = run_training(spec, ctx, out, resume=True)
    elapsed = time.perf_counter() - started
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    config = spec.config
    steps_per_s = (
        (config.num_updates - resumed_at / len(spec.cells))
        * config.num_envs
        * config.num_steps
        * len(spec.cells)
        / elapsed
    )
    return spec, ctx, bundles, rows, steps_per_s


def run_cell(env_name: str, seed: int, steps: int, quick: bool = False, overrides: dict | None = None) -> dict:
    """Train (or resume) one (env, seed) beta sweep, evaluate both policies, write result.json."""
    import jax

    from evagate.bundle import load_bundle

    tags = ablation_tags(steps, overrides, quick)
    out = cell_dir(env_name, seed, quick, tags)
    result_path = out / "result.json"
    stored = None if quick else committed_cells(tags) / f"{out.name}.json"
    for done in (result_path, stored):
        if done is not None and done.exists():
            return json.loads(done.read_text())
    spec, ctx, bundles, rows, steps_per_s = train_cell(env_name, seed, steps, out, overrides)
    cells = {}
    for cell, bundle_path in zip(spec.cells, bundles, strict=False):
        beta = cell["beta"]
        bundle = load_bundle(bundle_path)
        logged = min(max(minatar.buffer_episodes(rows, spec.config, beta), 16), MAX_LOGGED_EPISODES)
        evaluation = evaluate_policy(bundle, ctx, jax.random.PRNGKey(30_000 + seed), logged)
        cells[f"{beta:g}"] = {
            "beta": beta,
            "final_return": _final_return(rows, beta),
            "bundle": os.path.relpath(bundle_path, ROOT),
            **evaluation,
        }
    result = {
        "env": env_name,
        "seed": seed,
        "steps": steps,
        "commit": git_commit(),
        "config": spec.config.to_json(),
        "steps_per_s": steps_per_s,
        "cells": cells,
    }
    write_text(result_path, json.dumps(result, indent=2) + "\n")
    if stored is not None:  # a fresh checkout skips the cell
        write_text(stored, json.dumps(result, indent=2) + "\n")
    return result


def read_results(quick: bool = False, tags: dict | None = None) -> list[dict]:
    """Every finished cell of the grid (the quick grid, or an ablation): the run folder's and the
    committed copies. A finished cell not yet committed is copied (a cell trained by an earlier
    version of this script has no copy)."""
    prefix = "quick-" if quick else ""
    runs = cell_dir(ENVS[0], 0, quick, tags).parent
    committed = None if quick else committed_cells(tags)
    results = [r for env in ENVS for r in finished_cells(runs, f"{prefix}{env}-s*", committed)]
    for result in results if committed is not None else []:
        copy = committed / f"{result['env']}-s{result['seed']}.json"
        if not copy.exists():
            write_text(copy, json.dumps(result, indent=2) + "\n")
    return results


def write_report(command: str, quick: bool = False, total: int | None = None, tags: dict | None = None) -> Path:
    import numpy as np

    results = read_results(quick, tags)
    by_env = {env: [r for r in results if r["env"] == env] for env in ENVS}
    by_env = {env: rows for env, rows in by_env.items() if rows}
    fmt = lambda values, digits=2: mean_se(values, digits=digits)
    lines = [
        "# EvA-RL on Brax at a CPU budget (the paper's Tables 1 and 2)" + (f": {tag_label(tags)}" if tags else ""),
        "",
        f"Command: `{command}` (2-core CPU). Cells: `benchmarks/continuous_control.py`'s docstring. Budget per policy: "
        + ", ".join(sorted({f"{r['steps']:,} steps" for r in results}))
        + " (the paper: 2e7 steps, 2048 envs).",
        "Mean ± standard error over seeds. Errors are |J_est - J| against the Monte Carlo J of 512 episodes.",
        "",
        "## Table 1: evaluation error",
        "",
        "| env | seeds | J (A2C) | FQE | PDIS | DR | J (EvA-RL) | EvA-RL predictor | ratio to best OPE | paper |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for env, rows in by_env.items():
        base = [r["cells"]["0"] for r in rows]
        eva = [r["cells"]["0.0005"] for r in rows]
        ope = {name: [c["ope_errors"][name] for c in base] for name in OPE_ESTIMATORS}
        best = min(OPE_ESTIMATORS, key=lambda name: np.mean(ope[name]))
        predictor = [c["predictor_error"] for c in eva]
        ratio = np.mean(predictor) / np.mean(ope[best])
        lines.append(
            f"| {env} | {len(rows)} | {fmt([c['j_true'] for c in base])} | "
            + " | ".join(fmt(ope[name]) for name in OPE_ESTIMATORS)
            + f" | {fmt([c['j_true'] for c in eva])} | {fmt(predictor)} | {ratio:.2f} ({best.upper()}) | "
            f"{PAPER_RATIOS[env]:.2f} |"
        )
    lines += [
        "",
        "The same OPE estimators on the EvA-RL policies, and each predictor's per-state MAE |psi(s_D) - V(s_D)|:",
        "",
        "| env | policy | FQE | PDIS | DR | predictor (J_hat's error) | predictor per-state MAE | logged episodes |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for env, rows in by_env.items():
        for key, label in (("0", "A2C (beta 0)"), ("0.0005", "EvA-RL (beta 5e-4)")):
            cells = [r["cells"][key] for r in rows]
            lines.append(
                f"| {env} | {label} | "
                + " | ".join(fmt([c["ope_errors"][n] for c in cells]) for n in OPE_ESTIMATORS)
                + f" | {fmt([c['predictor_error'] for c in cells])} | {fmt([c['predictor_mae'] for c in cells])}"
                f" | {int(np.mean([c['ope_episodes'] for c in cells]))} |"
            )
    lines += [
        "",
        "## Table 2: return",
        "",
        "| env | A2C final return | EvA-RL final return | normalized (EvA-RL / A2C) | training steps/s (both cells) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for env, rows in by_env.items():
        base = [r["cells"]["0"]["final_return"] for r in rows]
        eva = [r["cells"]["0.0005"]["final_return"] for r in rows]
        # Normalized per seed (common random numbers), then averaged. Brax returns can be negative
        # (Reacher's are): the ratio is then > 1 when EvA-RL does worse, so the sign is spelled out.
        normalized = [e / b if b else float("nan") for e, b in zip(eva, base, strict=False)]  # no episode ended: 0
        note = " (negative returns: < 1 is better)" if np.mean(base) < 0 else ""
        speeds = [r["steps_per_s"] for r in rows if r["steps_per_s"] > 0]  # 0: evaluated after training ended
        lines.append(
            f"| {env} | {fmt(base, 1)} | {fmt(eva, 1)} | {fmt(normalized)}{note} | "
            + (f"{np.mean(speeds):,.0f} |" if speeds else "- |")
        )
    lines += [
        "",
        "Final return: the undiscounted return of the training episodes that ended in the last 20 updates",
        "(1000-step episodes). A ratio to an A2C return near 0 (Ant's) says little; read the returns beside it.",
        fqe_convergence_line(
            [c for r in results for c in r["cells"].values()],
            "fits",
            "FQE's convergence was not recorded in these cells; `continuous_control.py fqe-convergence` refits"
            " those still on disk and records it (brax-fqe-convergence.md).",
        ),
        "steps/s: both cells' steps over the wall time of the process that trained them; not a clean speed:",
        "the grid ran in the background beside other work on the 2-core machine.",
        "",
        f"Cells finished: {len(results)}{f' of {total}' if total else ''}; trained by commit "
        + ", ".join(sorted({r.get("commit", "unknown") for r in results}))
        + ".",
    ]
    path = RESULTS / ("quick-brax.md" if quick else f"brax-{tag_label(tags)}.md" if tags else "brax.md")
    write_text(path, "\n".join(lines) + "\n")
    return path


def fqe_convergence(command: str, fit: bool = True) -> Path:
    """Refit FQE on every finished cell whose bundles are still in runs/ (the grid's and its
    ablations'), on the same logged data and key as the cell's evaluation, and record how each fit
    ended: its backups, whether it converged, and its estimate beside the cell's stored one (equal
    when the refit reproduces the evaluation). Each fit is cached in runs/benchmarks/brax-fqe/;
    writes benchmarks/results/brax-fqe-convergence.md (`fit=False`: from the cached fits alone)."""
    import jax

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.suite import load_suite

    cache = RUNS.with_name("brax-fqe")
    rows, not_made, gone = [], 0, 0
    for result_path in sorted(RUNS.parent.glob("brax*/*-s*/result.json")):
        result = json.loads(result_path.read_text())
        folder = result_path.parent
        if folder.name.startswith("quick-") or folder.parent.name in ("brax-ship", cache.name):
            continue
        ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{result['env']}.yaml"))
        for key_name, cell in result["cells"].items():
            cached = cache / f"{folder.parent.name}-{folder.name}-beta{key_name}.json"
            if not cached.exists():
                on_disk = (ROOT / cell["bundle"]).exists()
                if not fit or not on_disk:
                    not_made += on_disk
                    gone += not on_disk
                    continue
                bundle = load_bundle(ROOT / cell["bundle"])
                started = time.perf_counter()
                evaluation_key = jax.random.PRNGKey(30_000 + result["seed"])  # run_cell's
                estimates, fqe = logged_ope(bundle, ctx, evaluation_key, cell["ope_episodes"], ("fqe",))
                record = {
                    "env": result["env"],
                    "seed": result["seed"],
                    "steps": result["steps"],
                    "beta": cell["beta"],
                    "episodes": cell["ope_episodes"],
                    "stored_fqe": cell["ope"]["fqe"],
                    "refit_fqe": estimates["fqe"],
                    "j_true": cell["j_true"],
                    "backups": fqe.backups,
                    "converged": fqe.converged,
                    "seconds": time.perf_counter() - started,
                }
                write_text(cached, json.dumps(record, indent=2) + "\n")
            rows.append(json.loads(cached.read_text()))
            print(rows[-1], flush=True)
    lines = [
        "# FQE's convergence on the Brax cells",
        "",
        f"Command: `{command}` (2-core CPU), after `benchmarks/continuous_control.py grid`.",
        "",
        "FQE refitted on the same logged episodes (the same key) as each cell's evaluation, for the cells whose",
        "bundles were still on disk (a cell with only its committed copy in brax-cells/ has no bundle). A fit",
        "runs at least max(T, 100) = 1000 Bellman backups, then until a backup moves J by at most 0.1%, and stops",
        "at 2000 (`evagate/ope/fqe.py`). 'stored': the estimate in the cell's result; 'refit': this run's, equal",
        "when the refit reproduces it.",
        "",
        "| env | seed | steps | beta | logged episodes | J | FQE stored | FQE refit | backups | converged |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
        *[
            f"| {r['env']} | {r['seed']} | {r['steps']:,} | {r['beta']:g} | {r['episodes']} | {r['j_true']:.2f} | "
            f"{r['stored_fqe']:.3f} | {r['refit_fqe']:.3f} | {r['backups']} | {'yes' if r['converged'] else 'no'} |"
            for r in rows
        ],
        "",
        f"Converged: {sum(r['converged'] for r in rows)} of {len(rows)} fits."
        + (
            f" {not_made} more fits of cells on disk are not made yet (the command without --cached makes them)."
            if not_made
            else ""
        )
        + (f" {gone} fits' bundles are no longer on disk." if gone else ""),
        "",
    ]
    path = RESULTS / "brax-fqe-convergence.md"
    write_text(path, "\n".join(lines))
    return path


SHIP_ENVS = ("reacher", "ant")  # the shipped bundles; HalfCheetah's are in its grid cells


def ship(steps: int) -> Path:
    """Train seed 0's beta sweep of each SHIP_ENVS env with the current code (the grid's cell
    again, in runs/benchmarks/brax-ship/, resumable), and copy its EvA-RL bundle to
    policies/brax/<env>-eva.ckpt and its A2C bundle to <env>-a2c.ckpt, with a README of their
    Monte Carlo J, J_hat and calibration. Retrained rather than copied so that the bundles'
    held-out calibration is the current trainer's."""
    import jax

    from evagate.bundle import load_bundle

    target = ROOT / "policies" / "brax"
    target.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Shipped Brax bundles",
        "",
        f"Made by `python benchmarks/continuous_control.py ship --steps {steps}` "
        "(seed 0's beta sweep of each env, the grid's cells retrained; the grid's numbers: benchmarks/results/"
        + ("brax.md" if steps == GRID_STEPS else "brax-1m.md")
        + ").",
        "J: Monte Carlo, 32 start states x 16 rollouts; J_hat: the bundle's own predictor on a fresh assessment.",
        "",
        "| bundle | env | steps | final training return | J (Monte Carlo) | J_hat | held-out calibration policies |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for env in SHIP_ENVS:
        spec, ctx, bundles, rows, _ = train_cell(env, 0, steps, RUNS.with_name("brax-ship") / f"{env}-s0")
        for cell, bundle_path in zip(spec.cells, bundles, strict=False):
            suffix = "eva" if cell["beta"] > 0 else "a2c"
            bundle = load_bundle(bundle_path)
            _, returns, predicted = truth_and_prediction(bundle, ctx, jax.random.PRNGKey(30_000))
            destination = target / f"{env}-{suffix}.ckpt"
            minatar.ship_bundle(bundle_path, destination)
            lines.append(
                f"| `{destination.name}` | brax:{env} | {steps:,} | {_final_return(rows, cell['beta']):.1f} | "
                f"{float(returns.mean()):.2f} | {float(predicted.mean()):.2f} | "
                f"{len(bundle.metadata.calibration['policies'])} |"
            )
    write_text(target / "README.md", "\n".join(lines) + "\n")
    return target


def main() -> None:
    git_commit()  # the commit of the code this process runs
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("grid", "report", "ship", "fqe-convergence"))
    parser.add_argument("--steps", type=int, default=GRID_STEPS, help=f"other than {GRID_STEPS:,}: an ablation")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--quick", action="store_true", help=f"{QUICK['steps']:,} steps, {QUICK['seeds']} seed")
    parser.add_argument("--cached", action="store_true", help="fqe-convergence: report the fits already made, fit none")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="ablation: a TrainConfig field's value; cells go to runs/benchmarks/brax-FIELD=VALUE "
        "(and, with another --steps, brax-steps=N)",
    )
    args = parser.parse_args()
    unknown = sorted(set(e for e in args.envs.split(",") if e) - set(ENVS))
    if unknown or not args.envs.strip(","):
        parser.error(f"--envs: {', '.join(unknown) or 'none given'}; choose from {', '.join(ENVS)}")
    if args.seeds < 1 or args.steps < 1:
        parser.error("--seeds and --steps must be at least 1")
    steps, seeds = (QUICK["steps"], QUICK["seeds"]) if args.quick else (args.steps, args.seeds)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        parser.error(str(exc))
    command = (
        "python benchmarks/continuous_control.py grid "
        + ("--quick" if args.quick else f"--steps {steps} --seeds {seeds}")
        + (f" --envs {args.envs}" if args.envs != ",".join(ENVS) else "")
        + "".join(f" --set {pair}" for pair in args.set)
    )
    if args.command == "grid":
        envs = [e for e in args.envs.split(",") if e]
        for seed in range(seeds):
            for env in envs:
                result = run_cell(env, seed, steps, args.quick, overrides)
                summary = ", ".join(
                    f"beta {k}: return {c['final_return']:.1f}, J {c['j_true']:.2f}, "
                    f"predictor err {c['predictor_error']:.2f}, "
                    + ", ".join(f"{n} {v:.2f}" for n, v in c["ope_errors"].items())
                    for k, c in result["cells"].items()
                )
                print(f"{env} seed {seed}: {summary}", flush=True)
                tags = ablation_tags(steps, overrides, args.quick)
                write_report(command, args.quick, seeds * len(envs), tags)
    elif args.command == "report":
        tags = ablation_tags(steps, overrides, args.quick)
        print(write_report(command, args.quick, seeds * len(args.envs.split(",")), tags))
    elif args.command == "fqe-convergence":
        print(fqe_convergence("python benchmarks/continuous_control.py fqe-convergence", fit=not args.cached))
    else:
        print(ship(steps))


if __name__ == "__main__":
    main()
