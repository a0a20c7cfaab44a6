"""Figs. 3 and 4 of the paper on this machine's MinAtar grid, and appendix G.1's gridworld row:
the co-learned predictor's error against OPE's on the same policies.

    python benchmarks/ope_comparison.py [--episodes 256] [--epsilon 0.1]
    python benchmarks/ope_comparison.py --quick      # on `minatar.py grid --quick`'s cells, 64 episodes

For every finished co-learned cell of `benchmarks/minatar.py grid` (its final policy, seed by
seed) the truth is the cell's Monte Carlo J (64 start states x 256 rollouts) and the predictor's
estimate is its J_hat from a fresh assessment (both in the cell's result.json). OPE gets logged
data of as many deployment episodes (horizon 200) as the predictor's buffer held at the end of
training ("the same amount of data observed by the predictor", section 4.1 (2)): the finished
episodes, at most 64 per policy, of the 32 newest policies that were not held out (about 1000 to
2000). The predictor saw each of those as a start state and a return; OPE sees whole trajectories.
They are logged by the evaluated policy itself (`--behaviour self`) or by the beta = 0 policy of the
same game and seed (`--behaviour a2c`, another policy's data), mixed with eps = 0.1 uniform actions.
Estimators: FQE, TIS, PDIS, DR (DR on FQE's Q).

Errors are |J_estimate - J| per policy, averaged over seeds (mean ± standard error): the error of
the number a gate acts on. (The grid's per-state predictor MAE is in benchmarks/results/minatar.md.)

- Fig. 3: EvA-RL policies (beta 0.01 and 0.1): predictor against each OPE estimator.
- Fig. 4: standard A2C (beta 0) evaluated by OPE against EvA-RL (beta 0.01) evaluated by its
  predictor: return normalized by A2C's, and the error of each pipeline's estimate.
- G.1: the gridworld's risky policy, its fitted linear predictor against OPE from safe-train-1's
  behaviour (eps 0.5, 1000 episodes).

Each cell's OPE result is cached in runs/benchmarks/ope/ (the same command resumes). Writes
benchmarks/results/ope-comparison.md and .png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
import minatar  # noqa: E402  (the grid's cells, games and paths)
from _common import fqe_convergence_line, mean_se, standard_error, write_text  # noqa: E402

ROOT = minatar.ROOT
CACHE = ROOT / "runs" / "benchmarks" / "ope"
RESULTS = minatar.RESULTS
ESTIMATORS = ("fqe", "tis", "pdis", "dr")


def buffer_episodes(result: dict) -> int:
    """Finished episodes in the predictor's buffer at the end of the cell's run (MinAtar's defaults)."""
    from evagate.train.config import TrainConfig

    rows = [
        json.loads(line)
        for line in (ROOT / result["bundle"]).parent.joinpath("metrics.jsonl").read_text().splitlines()
        if line.strip()
    ]
    return minatar.buffer_episodes(rows, TrainConfig())


def behaviour_bundle(result: dict, behaviour: str) -> Path:
    """`self`: the evaluated policy itself; `a2c`: the beta = 0 policy of the same game and seed."""
    if behaviour == "self" or result["beta"] == 0:
        return ROOT / result["bundle"]
    base = json.loads((minatar.grid_cell(result["game"], 0.0, result["seed"]) / "result.json").read_text())
    return ROOT / base["bundle"]


def ope_for_cell(result: dict, episodes: int, epsilon: float, cache: Path = CACHE, behaviour: str = "self") -> dict:
    """OPE point estimates of the cell's final policy (cached)."""
    name = Path(result["bundle"]).parent.name
    suffix = "" if behaviour == "self" else f"-from-{behaviour}"
    cached = cache / f"{name}-n{episodes}-eps{epsilon:g}{suffix}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    import jax

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.ope.collect import log_behaviour
    from evagate.ope.evaluate import point_estimates_and_convergence, prepare
    from evagate.suite import load_suite

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{result['game']}.yaml"))
    bundle = load_bundle(ROOT / result["bundle"])
    logger = load_bundle(behaviour_bundle(result, behaviour))
    key = jax.random.PRNGKey(20_000 + result["seed"])
    data = log_behaviour(
        ctx.deployment, logger.policy, logger.policy_params, key, episodes, ctx.loaded.suite.deployment.horizon, epsilon
    )
    estimates, fqe = point_estimates_and_convergence(prepare(bundle, ctx, data), ESTIMATORS, jax.random.fold_in(key, 1))
    assert fqe is not None  # FQE and DR are among the estimators
    out = {
        "cell": name,
        "episodes": episodes,
        "epsilon": epsilon,
        "estimates": estimates,
        "fqe_backups": fqe.backups,
        "fqe_converged": fqe.converged,
    }
    write_text(cached, json.dumps(out, indent=2) + "\n")
    return out


def gridworld_row() -> dict:
    import jax

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.gate.assess import predicted_estimate
    from evagate.ope.collect import log_behaviour
    from evagate.ope.evaluate import point_estimates, prepare
    from evagate.suite import load_suite

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / "gridworld.yaml"))
    policies = ROOT / "policies" / "gridworld"
    risky, behaviour = load_bundle(policies / "risky.ckpt"), load_bundle(policies / "safe-train-1.ckpt")
    data = log_behaviour(
        ctx.deployment,
        behaviour.policy,
        behaviour.policy_params,
        jax.random.PRNGKey(0),
        1000,
        ctx.loaded.suite.deployment.horizon,
        0.5,
    )
    estimates = point_estimates(prepare(risky, ctx, data), ESTIMATORS, jax.random.PRNGKey(1))
    predicted = predicted_estimate(risky, load_bundle(policies / "predictor.ckpt"), ctx)
    return {"truth": -10.0, "predictor": predicted.j_hat, **estimates}


def plot(rows: list[dict], path: Path, logged_by: str) -> None:
    """Fig. 3: per game, the error of the predictor and of each OPE estimator on EvA-RL policies
    (beta 0.01 and 0.1 pooled), mean ± standard error, on a log scale; `logged_by` says whose
    behaviour the OPE data are."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    games = [g for g in minatar.GAMES if any(r["game"] == g and r["beta"] > 0 for r in rows)]
    if not games:
        return
    methods = ("predictor", *ESTIMATORS)
    fig, ax = plt.subplots(figsize=(2.2 + 1.8 * len(games), 3.6))
    width = 0.8 / len(methods)
    for j, method in enumerate(methods):
        means, errors = [], []
        for game in games:
            cell = [r for r in rows if r["game"] == game and r["beta"] > 0]
            values = np.asarray([r["predictor_error"] if method == "predictor" else r["errors"][method] for r in cell])
            means.append(values.mean())
            errors.append(standard_error(values))
        ax.bar(
            np.arange(len(games)) + j * width,
            means,
            width,
            yerr=errors,
            capsize=2,
            label=method if method == "predictor" else method.upper(),
        )
    ax.set_xticks(np.arange(len(games)) + 0.4 - width / 2, games)
    ax.set_yscale("log")
    ax.set_ylabel("|J estimate - J|")
    runs = sorted({sum(r["game"] == g and r["beta"] > 0 for r in rows) for g in games})
    count = str(runs[0]) if runs[0] == runs[-1] else f"{runs[0]}-{runs[-1]}"
    ax.set_title(
        f"Error of each estimate of J on EvA-RL policies (beta 0.01 and 0.1), OPE data logged by {logged_by};\n"
        f"bars: mean, error bars: ± standard error over {count} policies per game",
        fontsize=8,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    temporary = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(temporary, dpi=100)
    plt.close(fig)
    temporary.replace(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="logged episodes per policy (default: as many as the predictor's buffer held)",
    )
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument(
        "--behaviour",
        choices=("self", "a2c"),
        default="self",
        help="who logs the OPE data: the evaluated policy itself, or the beta = 0 policy "
        "of the same game and seed (the usual OPE setting: another policy's data)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="the cells of `minatar.py grid --quick`, 64 logged episodes per policy"
    )
    args = parser.parse_args()
    episodes = 64 if args.quick else args.episodes
    cache = CACHE
    if args.quick:
        minatar._use_quick_layout()
        cache = CACHE.with_name("ope-quick")
    command = "python benchmarks/ope_comparison.py" + (
        " --quick" if args.quick else (f" --episodes {episodes}" if episodes else "") + f" --epsilon {args.epsilon:g}"
    )
    command += f" --behaviour {args.behaviour}" if args.behaviour != "self" else ""
    cells = [r for game in minatar.GAMES for r in minatar.read_results(f"{game}-") if r["mode"] == "co-learn"]
    rows = []
    for result in cells:
        ope = ope_for_cell(result, episodes or buffer_episodes(result), args.epsilon, cache, args.behaviour)
        errors = {name: abs(value - result["j_true"]) for name, value in ope["estimates"].items()}
        rows.append(
            {
                **result,
                "errors": errors,
                "predictor_error": abs(result["j_hat"] - result["j_true"]),
                "fqe_converged": ope.get("fqe_converged"),
                "fqe_backups": ope.get("fqe_backups"),
            }
        )
        print(
            f"{ope['cell']}: J {result['j_true']:.3f}, predictor {result['j_hat']:.3f}, "
            + ", ".join(f"{k} {v:.3f}" for k, v in ope["estimates"].items()),
            flush=True,
        )
    grid = gridworld_row()

    lines = [
        "# The predictor against OPE (the paper's Figs. 3 and 4, appendix G.1)",
        "",
        f"Command: `{command}` (2-core CPU), on the finished cells of `benchmarks/minatar.py grid`.",
        "Error: |J_estimate - J| per policy (J: 64 start states x 256 Monte Carlo rollouts), mean ± standard",
        "error over seeds. OPE data: "
        + (f"{episodes} episodes" if episodes else "as many episodes as the predictor's buffer held")
        + " of "
        + ("the same policy" if args.behaviour == "self" else "the beta = 0 policy of the same game and seed")
        + f" with eps = {args.epsilon:g} uniform actions.",
        fqe_convergence_line(rows, "cells", "FQE's convergence was not recorded for these cells."),
        "",
        "## Fig. 3: EvA-RL policies, the co-learned predictor against OPE",
        "",
        "| game | beta | seeds | predictor | " + " | ".join(e.upper() for e in ESTIMATORS) + " |",
        "| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in ESTIMATORS) + " |",
    ]
    for game in minatar.GAMES:
        for beta in (0.01, 0.1):
            cell = [r for r in rows if r["game"] == game and r["beta"] == beta]
            if cell:
                lines.append(
                    f"| {game} | {beta:g} | {len(cell)} | {mean_se([r['predictor_error'] for r in cell])} | "
                    + " | ".join(mean_se([r["errors"][e] for r in cell]) for e in ESTIMATORS)
                    + " |"
                )
    lines += [
        "",
        "## Fig. 4: standard A2C + OPE against EvA-RL (beta 0.01) + predictor",
        "",
        "| game | seeds (A2C / EvA-RL) | EvA-RL return / A2C return | A2C + best OPE error (estimator) | "
        "EvA-RL + predictor error |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for game in minatar.GAMES:
        a2c = [r for r in rows if r["game"] == game and r["beta"] == 0]
        eva = [r for r in rows if r["game"] == game and r["beta"] == 0.01]
        if not a2c or not eva:
            continue
        best = min(ESTIMATORS, key=lambda e: np.mean([r["errors"][e] for r in a2c]))
        ratio = np.mean([r["final_return"] for r in eva]) / np.mean([r["final_return"] for r in a2c])
        lines.append(
            f"| {game} | {len(a2c)} / {len(eva)} | {ratio:.3f} | "
            f"{mean_se([r['errors'][best] for r in a2c])} ({best.upper()}) | "
            f"{mean_se([r['predictor_error'] for r in eva])} |"
        )
    lines += [
        "",
        "## Appendix G.1: the gridworld's risky policy (J = -10)",
        "",
        "| method | J estimate | error |",
        "| --- | ---: | ---: |",
        *[
            f"| {name} | {grid[name]:.3f} | {abs(grid[name] - grid['truth']):.3f} |"
            for name in ("predictor", *ESTIMATORS)
        ],
        "",
        "The G.1 predictor (linear, fitted on three safe policies) predicts -8/3 for the risky policy: the",
        "sign is right, which is all Eq. 57's gate needs, but the value is not; OPE from a safe policy's",
        "data with eps = 0.5 recovers -10 because those data cover the risky path.",
        "",
    ]
    prefix = minatar.RESULTS_PREFIX + ("" if args.behaviour == "self" else f"{args.behaviour}-")
    lines += [
        f"![Fig. 3: |J estimate - J| of the predictor and of OPE, EvA-RL policies]({prefix}ope-comparison.png)",
        "",
    ]
    plot(
        rows,
        RESULTS / f"{prefix}ope-comparison.png",
        "the evaluated policy" if args.behaviour == "self" else "the same seed's beta = 0 A2C policy",
    )
    write_text(RESULTS / f"{prefix}ope-comparison.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
