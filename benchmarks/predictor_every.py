"""The predictor fitted on every n-th update only (`TrainConfig.predictor_every`): its effect on
return and predictor MAE, beside the paper's every-update fit.

    python benchmarks/predictor_every.py [--steps 2000000] [--seeds 3] [--every 1 10] [--games breakout asterix]
        [--xla-defaults]

Per game (Breakout, Asterix) and n: EvA-RL (beta 0.01, co-learned), the seeds vmapped in one job
(under vmap both branches of the fit's lax.cond run, so this job's wall time is not the speed of
a lone seed; `benchmarks/throughput.py` measures that). Final return: the training episodes of
the last 20 updates; predictor MAE: |psi(s_D; Xi_A) - V(s_D)| over 64 start states, V by 256 Monte
Carlo rollouts each (as in benchmarks/minatar.py). Each (game, n) is cached under
runs/benchmarks/predictor-every/ (the same command resumes); writes
benchmarks/results/predictor-every.md (another choice of games or seeds: predictor-every-GAMES-sS.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, cached_json, mean_se, write_text  # noqa: E402
from minatar import LAST_UPDATES, monte_carlo_truth  # noqa: E402

RUNS = ROOT / "runs" / "benchmarks" / "predictor-every"
GAMES = ("breakout", "asterix")


def cell_name(game: str, every: int, steps: int, seeds: int, xla_defaults: bool) -> str:
    return f"{game}-every{every}-s{seeds}-{steps}" + ("-xla-defaults" if xla_defaults else "")


def run_cell(game: str, every: int, steps: int, seeds: int, xla_defaults: bool = False) -> list[dict]:
    """Train (or resume) the seeds of one (game, n) and evaluate each seed's final pair; with
    `xla_defaults` the update is compiled at XLA's default options, not training's."""
    import jax
    import numpy as np

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext, measure_behaviour
    from evagate.suite import load_suite
    from evagate.train.driver import TrainSpec, config_for_suite, run_training

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    config = config_for_suite(ctx, total_timesteps=steps, beta=0.01, predictor_every=every)
    out = RUNS / cell_name(game, every, steps, seeds, xla_defaults)
    bundles = run_training(
        TrainSpec(config=config, seed=0, num_seeds=seeds, checkpoint_every=50),
        ctx,
        out,
        resume=True,
        compiler_options={} if xla_defaults else None,
    )
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    results = []
    for seed, bundle_path in enumerate(bundles):
        tail = [r for r in rows if r["seed"] == seed][-LAST_UPDATES:]
        finished = sum(r["episodes"] for r in tail)
        bundle = load_bundle(bundle_path)
        key = jax.random.PRNGKey(10_000 + seed)
        behaviour = measure_behaviour(bundle, ctx, key)
        truth, predicted = monte_carlo_truth(bundle, ctx, behaviour, jax.random.fold_in(key, 1))
        results.append(
            {
                "seed": seed,
                "final_return": sum(r["episodic_return"] * r["episodes"] for r in tail) / max(finished, 1),
                "predictor_mae": float(np.mean(np.abs(predicted - truth))),
                "j_true": float(truth.mean()),
                "j_hat": float(predicted.mean()),
            }
        )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2_000_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--every", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--games", nargs="+", choices=GAMES, default=list(GAMES))
    parser.add_argument(
        "--xla-defaults", action="store_true", help="also train n = 1 at XLA's default options (before and after)"
    )
    args = parser.parse_args()
    games = tuple(args.games)
    command = (
        f"python benchmarks/predictor_every.py --steps {args.steps} --seeds {args.seeds} --every "
        + " ".join(str(n) for n in args.every)
        + ("" if games == GAMES else " --games " + " ".join(games))
        + (" --xla-defaults" if args.xla_defaults else "")
    )
    lines = [
        "# The predictor fitted on every n-th update: return and predictor MAE",
        "",
        f"Command: `{command}` (2-core CPU). EvA-RL, beta 0.01, co-learned predictor (appendix D sizes),",
        f"{args.steps:,} steps, seeds 0-{args.seeds - 1}; n = 1 is Algorithm 1 (a fit of 5 predictor steps every update).",
        "Final return: training episodes of the last 20 updates. Predictor MAE: |psi(s_D; Xi_A) - V(s_D)| over",
        "64 start states, V by 256 Monte Carlo rollouts each. Mean ± standard error over the seeds.",
        "",
        "The update is compiled with the XLA options `evagate train` gives it (single-threaded Eigen in place",
        "of YNNPACK on CPU); rows marked *XLA defaults* train the same seeds compiled at XLA's defaults, which",
        "round differently and run slower but compute the same update.",
        "",
        "| game | n | compiled | final return | predictor MAE | J (MC) | J_hat |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    cells = [(every, False) for every in args.every] + ([(1, True)] if args.xla_defaults else [])
    for game in games:
        for every, xla_defaults in cells:
            cell = cached_json(
                RUNS / f"{cell_name(game, every, args.steps, args.seeds, xla_defaults)}.json",
                lambda game=game, every=every, xla_defaults=xla_defaults: run_cell(
                    game, every, args.steps, args.seeds, xla_defaults
                ),
            )
            print(f"{game} every {every}{' (XLA defaults)' if xla_defaults else ''}: {cell}", flush=True)
            compiled = "XLA defaults" if xla_defaults else "training's options"
            lines.append(
                f"| {game} | {every} | {compiled} | {mean_se([r['final_return'] for r in cell], digits=2)} | "
                f"{mean_se([r['predictor_mae'] for r in cell])} | {mean_se([r['j_true'] for r in cell], digits=2)} | "
                f"{mean_se([r['j_hat'] for r in cell], digits=2)} |"
            )
    # Another selection of games or seeds is a report of its own beside the default one.
    selection = "" if (games, args.seeds) == (GAMES, 3) else f"-{'-'.join(games)}-s{args.seeds}"
    write_text(RESULTS / f"predictor-every{selection}.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
