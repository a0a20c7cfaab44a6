"""What training's XLA options (`evagate.train.eva_a2c.update_compiler_options`) buy: one training
update compiled twice in one process, with the options and at XLA's defaults, on the same state,
timed in alternating chunks (the order swapped every round, so the machine's drift falls on both).

    python benchmarks/compiler_options.py [--suite breakout ...] [--rounds 8]

Cases: EvA-RL (the suite's config from `config_for_suite`, beta 0.01 on MinAtar and the paper's
5e-4 on Brax, the co-learned predictor) on Breakout, Asterix, Reacher and HalfCheetah, and A2C
without predictor updates (beta 0, `predictor_updates=0`: the options are not given to it in
training) on Breakout and Asterix, compiled with them here to show why not. One seed, vmapped as the driver runs it. Also the
largest difference between the two compiles' metrics after one update. Writes
benchmarks/results/compiler-options.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, alternating_seconds, write_text  # noqa: E402

BRAX = ("reacher", "halfcheetah")
CASES = {
    "EvA-RL": {},
    "A2C, no predictor updates": {"beta": 0.0, "predictor_updates": 0},
}
DEFAULT_RUNS = [("breakout", "EvA-RL"), ("asterix", "EvA-RL"), ("reacher", "EvA-RL"), ("halfcheetah", "EvA-RL")]
DEFAULT_RUNS += [("breakout", "A2C, no predictor updates"), ("asterix", "A2C, no predictor updates")]
CHUNK = 3  # updates per timed chunk


def paired(suite: str, case: str, rounds: int) -> dict:
    """speed(training's options) / speed(XLA's defaults) over `rounds` alternating chunks."""
    import jax
    import numpy as np

    from evagate.api import suite_context
    from evagate.train.driver import config_for_suite
    from evagate.train.eva_a2c import PREDICTOR_CPU_OPTIONS, make_train, update_compiler_options

    ctx = suite_context(ROOT / "suites" / f"{suite}.yaml")
    beta = 5e-4 if suite in BRAX else 0.01
    config = config_for_suite(ctx, **{"beta": beta, "warmup_samples": 0, **CASES[case]})
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    options = PREDICTOR_CPU_OPTIONS  # also where training does not give them: to show why not
    state0 = jax.jit(jax.vmap(fns.init))(jax.random.split(jax.random.PRNGKey(0), 1))
    steps = {}
    first_metrics = {}
    for name, opts in (("options", options), ("defaults", {})):
        update = jax.jit(jax.vmap(fns.update), compiler_options=opts)
        state, first_metrics[name] = jax.block_until_ready(update(state0))
        steps[name] = (update, state)
    gaps = [
        np.abs(np.asarray(first_metrics["options"][k]) - np.asarray(first_metrics["defaults"][k]))
        for k in first_metrics["options"]
        if np.issubdtype(np.asarray(first_metrics["options"][k]).dtype, np.floating)
    ]
    metric_difference = max(float(np.max(gap[np.isfinite(gap)], initial=0.0)) for gap in gaps)  # NaN: no MAE yet
    seconds = alternating_seconds(steps, rounds, CHUNK)
    ratios = [d / o for d, o in zip(seconds["defaults"], seconds["options"], strict=True)]
    per_chunk = config.num_envs * config.num_steps * CHUNK
    return {
        "given": bool(update_compiler_options(config, "cpu")),
        "with_options": per_chunk / statistics.median(seconds["options"]),
        "defaults": per_chunk / statistics.median(seconds["defaults"]),
        "median": statistics.median(ratios),
        "low": min(ratios),
        "high": max(ratios),
        "metric_difference": metric_difference,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", action="append", help="repeatable (with the EvA-RL case); default: the six cases")
    parser.add_argument("--rounds", type=int, default=8)
    args = parser.parse_args()
    runs = [(suite, "EvA-RL") for suite in args.suite] if args.suite else DEFAULT_RUNS
    rows = []
    for suite, case in runs:
        r = paired(suite, case, args.rounds)
        print(f"{suite} {case}: {r['median']:.2f} ({r['low']:.2f}-{r['high']:.2f})", flush=True)
        given = "yes" if r["given"] else "no"
        rows.append(
            f"| {suite} | {case} | {given} | {r['with_options']:,.0f} | {r['defaults']:,.0f} | "
            f"**{r['median']:.2f}** | {r['low']:.2f} - {r['high']:.2f} | {r['metric_difference']:.1e} |"
        )
    suites = "" if not args.suite else "".join(f" --suite {s}" for s in args.suite)
    lines = [
        "# Training's XLA options against XLA's defaults",
        "",
        f"Command: `python benchmarks/compiler_options.py{suites} --rounds {args.rounds}` (2-core CPU, nothing else "
        "running).",
        "",
        "The options: `xla_cpu_multi_thread_eigen: False`, `xla_cpu_experimental_ynn_fusion_type: ''` (matrix "
        "products on single-threaded Eigen, not YNNPACK). One update compiled both ways in one process, timed in "
        f"{args.rounds} alternating chunks of {CHUNK} updates; speed-up: the median of the chunks' time ratios "
        "(defaults / options), beside their range. Steps/s: the medians' (one seed, vmapped as `evagate train` "
        "runs it). Metric difference: the largest |difference| of any metric after one update from the same state.",
        "",
        "| suite | update | given the options in training | env-steps/s, options | env-steps/s, defaults | "
        "speed-up | range | metric difference |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
        *rows,
        "",
    ]
    write_text(RESULTS / "compiler-options.md", "\n".join(lines))


if __name__ == "__main__":
    main()
