"""The pair predictor with and without population co-learning (`evagate train --population-copies`),
measured on the held-out test split of the game's zoo.

    python benchmarks/population_colearning.py [--game breakout] [--steps 5000000] [--copies 4] [--every 5]

Two EvA-RL runs of the same seed and budget (beta 0.01): Algorithm 1 as the paper has it, and the same
run whose predictor also fits the triples of perturbed copies of the policy and of its older
snapshots. Each run's pair predictor is then gated against the zoo's test candidates (training runs
that played no part in either run) twice: with its own in-run calibration (accepted here only to
measure it), and recalibrated on the zoo's calibration split (`evagate calibrate --zoo`). Truth: the
zoo's Monte Carlo J. Also each run's cost in environment steps and its final policy's J.

Runs resume (`evagate train --resume`), gate rows are cached under runs/benchmarks/population/;
writes benchmarks/results/population-colearning.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, cached_json, write_text  # noqa: E402
from gate_accuracy import ZOOS, gate_row, metrics, truth_of, with_gate  # noqa: E402

RUNS = ROOT / "runs" / "benchmarks" / "population"


def train(game: str, name: str, steps: int, extra: list[str]) -> Path:
    out = RUNS / game / name
    bundle = out / "seed-0.ckpt"
    if bundle.exists():
        return bundle
    command = [
        "evagate",
        "train",
        "--suite",
        str(ROOT / "suites" / f"{game}.yaml"),
        "--out",
        str(out),
        "--steps",
        str(steps),
        "--beta",
        "0.01",
        *extra,
    ]
    if (out / "checkpoint").exists():
        command.append("--resume")
    subprocess.run(command, check=True)
    return bundle


def zoo_calibrated(pair_path: Path, ctx, zoo: Path) -> Path:
    from evagate.bundle import load_bundle, save_bundle
    from evagate.gate.calibrate import refreshed_metadata, zoo_calibration_record

    path = pair_path.with_name("zoo-calibrated.ckpt")
    if not path.exists():
        pair = load_bundle(pair_path)
        entries = zoo_calibration_record(pair, zoo, ctx)
        save_bundle(
            path,
            refreshed_metadata(pair, entries, ctx, 0, provenance="zoo", source=zoo.name),
            policy_params=pair.policy_params,
            predictor_params=pair.predictor_params,
            overwrite=True,
        )
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="breakout")
    parser.add_argument("--steps", type=int, default=5_000_000)
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--every", type=int, default=5)
    args = parser.parse_args()

    from evagate.bundle import load_bundle
    from evagate.evaluation.measure import SuiteContext
    from evagate.population.manifest import read_manifest
    from evagate.suite import load_suite

    game, zoo = args.game, ZOOS / f"{args.game}.zoo"
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    manifest = read_manifest(zoo)
    variants = {
        "Algorithm 1": train(game, "off", args.steps, []),
        "population co-learning": train(
            game,
            f"copies{args.copies}-every{args.every}",
            args.steps,
            ["--population-copies", str(args.copies), "--population-every", str(args.every)],
        ),
    }
    in_run_ctx = with_gate(ctx, accept_calibration=["in-run"])
    names = manifest.names("test")
    threshold = ctx.loaded.suite.gate.threshold
    summary = []
    for label, path in variants.items():
        folder = path.parent
        pair = load_bundle(path)
        recalibrated = load_bundle(zoo_calibrated(path, ctx, zoo))
        rows = []
        for index, name in enumerate(names):
            member = manifest.members[name]

            def make(member=member, index=index):
                candidate = load_bundle(zoo / member.bundle)
                return {
                    "j": member.value,
                    "in-run": gate_row(candidate, pair, in_run_ctx, 1000 + index),
                    "zoo": gate_row(candidate, recalibrated, ctx, 1000 + index),
                }

            rows.append(cached_json(folder / "rows" / f"{name}.json", make))
        policy_j = cached_json(folder / "policy-j.json", lambda: list(truth_of(pair, ctx, 50_000)))
        log = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        summary.append(
            {
                "label": label,
                "rows": rows,
                "policy_j": policy_j,
                "sha": pair.sha256,
                "final_return": float(np.mean([r["episodic_return"] for r in log[-20:]])),
                "in-run": metrics(rows, "in-run", threshold, "conformal", policy_j[0]),
                "zoo": metrics(rows, "zoo", threshold, "conformal", policy_j[0]),
                "mae": float(np.mean([abs(r["zoo"]["j_hat"] - r["j"]) for r in rows])),
                "spread": float(np.std([r["zoo"]["j_hat"] for r in rows])),
            }
        )
    write_report(summary, args, ctx, len(names))


def population_steps(args, ctx) -> tuple[int, int]:
    """Environment steps of one run: the A2C batches, and the copies' assessments and episodes."""
    from evagate.train.driver import config_for_suite

    config = config_for_suite(ctx, total_timesteps=args.steps)
    rounds = -(-config.num_updates // args.every)
    a = ctx.loaded.suite.assessment
    per_copy = config.population_episodes * config.deployment_horizon + ctx.k * a.rollouts_per_state * a.horizon
    return config.num_updates * config.num_envs * config.num_steps, rounds * args.copies * per_copy


def write_report(summary: list[dict], args, ctx, test: int) -> None:

    a2c_steps, copy_steps = population_steps(args, ctx)
    command = "python benchmarks/population_colearning.py " + " ".join(sys.argv[1:])
    threshold = ctx.loaded.suite.gate.threshold
    lines = [
        f"# Population co-learning: the pair predictor across policies ({args.game})",
        "",
        f"Command: `{command.strip()}`",
        "",
        f"Two EvA-RL runs (seed 0, beta 0.01, {args.steps:,} steps, `suites/{args.game}.yaml`): Algorithm 1, and "
        f"the same run with `--population-copies {args.copies} --population-every {args.every}` (the copies' "
        f"assessments and whole episodes add {copy_steps:,} environment steps to the A2C batches' "
        f"{a2c_steps:,}: {copy_steps / a2c_steps:.0%}). Candidates: the {test} test members of "
        f"`runs/zoo/{args.game}.zoo` (held-out training runs and their perturbed copies, fresh initialisations, "
        f"the uniform policy); truth: their Monte Carlo J. The gate: conformal interval, threshold {threshold}. "
        "Recalibrated: the same predictor with the zoo's calibration split as its calibration record.",
        "",
        "| run | policy J | training return | Spearman | MAE | J_hat spread | calibration | coverage | "
        "false accepts | false rejects | median half-width |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in summary:
        for key, name in (("in-run", "its own (in-run)"), ("zoo", "zoo calibration split")):
            m = s[key]
            lines.append(
                f"| {s['label']} | {s['policy_j'][0]:.3f} ± {s['policy_j'][1]:.3f} | {s['final_return']:.2f} | "
                f"{m['spearman']:.2f} | {s['mae']:.3f} | {s['spread']:.3f} | {name} | {m['coverage']:.2f} | "
                f"{_rate(m['false_accept'])} | {_rate(m['false_reject'])} | {m['median_half_width']:.3g} |"
            )
    lines += [
        "",
        "Spearman, MAE and spread (the standard deviation of J_hat across candidates) are of J_hat, "
        "which does not depend on the calibration. Content sha256 of the pairs: "
        + ", ".join(f"{s['label']} `{s['sha'][:12]}`" for s in summary)
        + ".",
        "",
    ]
    path = RESULTS / f"population-colearning{'' if args.game == 'breakout' else '-' + args.game}.md"
    write_text(path, "\n".join(lines))
    print(f"wrote {path}")


def _rate(pair) -> str:
    bad, total = pair
    return f"{bad / total:.2f} ({bad}/{total})" if total else "- (0/0)"


if __name__ == "__main__":
    main()
