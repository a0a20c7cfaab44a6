"""The sim-to-real example: train in the gymnax CartPole simulator, gate a policy whose
deployment is gymnasium's CartPole-v1 (the "real" system).

    python benchmarks/sim_to_real.py [--quick]

Every step is an `evagate` command, printed before it runs and skipped when its output exists, so
the script resumes after a kill and its log is the recipe (docs/gymnasium.md):

1. start states: a bootstrap set from uniform-random rollouts in the simulator, a base A2C policy
   (500k steps) trained on it, then the suite's five states from the base policy's rollouts;
2. the EvA-RL pair (beta 0.01) and a standard A2C policy (beta 0), trained in the simulator;
3. a pool of held-out policies (EvA-RL retrains: five other seeds at four budgets), never seen
   by the predictor: the calibration policies; and a weak and a middling standard A2C candidate;
4. `evagate calibrate --transfer-from suites/cartpole.yaml --suite suites/cartpole-real.yaml`:
   the predictor is calibrated on fresh rollouts of the held-out policies *in gymnasium*, so its
   error bound covers the simulator-to-real gap, and the bundle is tied to the real suite;
5. each candidate is gated on the real suite, verified there (Monte Carlo in gymnasium) and in the
   simulator, and the table goes to benchmarks/results/sim-to-real.md; the calibrated pair, the
   standard A2C candidate and the weak one are copied to policies/cartpole/.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
import minatar  # noqa: E402  (the shared bundle copy)
from _common import RESULTS, ROOT, write_text  # noqa: E402

SIM, REAL = "suites/cartpole.yaml", "suites/cartpole-real.yaml"
POOL_SEEDS, POOL_SEED = 5, 200
POOL_BUDGETS = (300_000, 600_000, 1_000_000, 1_500_000)


def run(args: list[str], creates: Path | None = None, log: list[str] | None = None, check: bool = True) -> int:
    """Run `evagate ARGS` from the repository root unless `creates` exists; record the command."""
    command = "evagate " + " ".join(shlex.quote(a) for a in args)
    if log is not None:
        log.append(command)
    if creates is not None and (ROOT / creates).exists():
        print(f"[skip: {creates} exists] {command}", flush=True)
        return 0
    print(f"$ {command}", flush=True)
    out = Path(args[args.index("--out") + 1]) if args[0] == "train" else None
    resume = ["--resume"] if out is not None and (ROOT / out / "checkpoint").exists() else []  # after a kill
    code = subprocess.run(
        [sys.executable, "-m", "evagate", *args, *resume], cwd=ROOT, stdin=subprocess.DEVNULL
    ).returncode
    if check and code != 0:
        raise SystemExit(f"failed ({code}): {command}")
    return code


def report_of(args: list[str], json_path: Path) -> dict:
    run([*args, "--json", str(json_path)], check=False)
    return json.loads((ROOT / json_path).read_text())


def quick_suites(runs: Path) -> tuple[str, str]:
    """Copies of the two CartPole suites in `runs/suites/`, naming the start-state file beside them
    and pinning no predictor (the quick run's own is given with --predictor)."""
    folder = runs / "suites"
    (ROOT / folder).mkdir(parents=True, exist_ok=True)
    copies = []
    for shipped in (SIM, REAL):
        suite = yaml.safe_load((ROOT / shipped).read_text())
        suite["assessment"]["start_states"] = "cartpole.states.npz"
        suite["gate"].pop("predictor", None)
        copy = folder / Path(shipped).name
        write_text(ROOT / copy, yaml.safe_dump(suite, sort_keys=False))
        copies.append(str(copy))
    return copies[0], copies[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny budgets (minutes), results under runs/ only")
    args = parser.parse_args()
    scale = 0.1 if args.quick else 1.0
    # Paths relative to the repository root (the commands run there), so the recipe reads anywhere.
    runs = Path("runs") / ("sim-to-real-quick" if args.quick else "sim-to-real")
    (ROOT / runs).mkdir(parents=True, exist_ok=True)
    recipe: list[str] = []
    steps = lambda n: str(max(int(n * scale), 6400))  # noqa: E731 - one A2C batch at least
    # The full run remakes the shipped suites' start states; a quick one works on copies of the
    # suites under runs/, so the shipped suites and the gates pinned to them stay as they are.
    sim_suite, real_suite = quick_suites(runs) if args.quick else (SIM, REAL)

    # 1. Start states (the MinAtar suites' recipe, suites/README.md).
    states = Path(sim_suite).parent / "cartpole.states.npz"
    base, sampled = runs / "base" / "seed-0.ckpt", runs / "states.done"
    if not (ROOT / sampled).exists():
        if not (ROOT / base).exists():
            run(
                [
                    "suite",
                    "sample",
                    "--env",
                    "gymnax:CartPole-v1",
                    "--k",
                    "5",
                    "--episodes",
                    "16",
                    "--steps",
                    "100",
                    "--seed",
                    "0",
                    "--out",
                    str(states),
                    "--overwrite",
                ],
                log=recipe,
            )
        run(
            [
                "train",
                "--suite",
                sim_suite,
                "--out",
                str(runs / "base"),
                "--beta",
                "0",
                "--steps",
                steps(500_000),
                "--checkpoint-every",
                "25",
            ],
            creates=base,
            log=recipe,
        )
        run(
            [
                "suite",
                "sample",
                "--env",
                "gymnax:CartPole-v1",
                "--from",
                str(base),
                "--k",
                "5",
                "--episodes",
                "16",
                "--steps",
                "100",
                "--seed",
                "0",
                "--out",
                str(states),
                "--overwrite",
            ],
            log=recipe,
        )
        (ROOT / sampled).write_text("\n".join(recipe) + "\n")
    else:
        recipe += (ROOT / sampled).read_text().splitlines()  # the commands that made the states, from the first run

    # 2. The pair and a standard A2C policy, in the simulator.
    eva, a2c = runs / "eva" / "seed-0.ckpt", runs / "a2c" / "seed-1.ckpt"
    run(
        ["train", "--suite", sim_suite, "--out", str(runs / "eva"), "--beta", "0.01", "--steps", steps(1_500_000)],
        creates=eva,
        log=recipe,
    )
    run(
        [
            "train",
            "--suite",
            sim_suite,
            "--out",
            str(runs / "a2c"),
            "--beta",
            "0",
            "--steps",
            steps(1_500_000),
            "--seed",
            "1",
        ],
        creates=a2c,
        log=recipe,
    )

    # 3. Held-out policies like the candidates this gate is for: EvA-RL retrains (other seeds,
    #    several budgets). The pair's predictor only ever saw its own run's policies; calibrated on
    #    standard-A2C policies of all budgets instead, it was far off (benchmarks/results/sim-to-real.md).
    pool: list[Path] = []
    for budget in POOL_BUDGETS:
        out = runs / f"eva-pool-{budget // 1000}k"
        run(
            [
                "train",
                "--suite",
                sim_suite,
                "--out",
                str(out),
                "--beta",
                "0.01",
                "--steps",
                steps(budget),
                "--seeds",
                str(POOL_SEEDS),
                "--seed",
                str(POOL_SEED),
            ],
            creates=out / f"seed-{POOL_SEED + POOL_SEEDS - 1}.ckpt",
            log=recipe,
        )
        pool += [out / f"seed-{POOL_SEED + i}.ckpt" for i in range(POOL_SEEDS)]
    # A weak and a middling candidate: standard A2C at 100k and 400k steps.
    weak, middling = runs / "a2c-100k" / "seed-100.ckpt", runs / "a2c-400k" / "seed-100.ckpt"
    for budget, path in ((100_000, weak), (400_000, middling)):
        run(
            [
                "train",
                "--suite",
                sim_suite,
                "--out",
                str(path.parent),
                "--beta",
                "0",
                "--steps",
                steps(budget),
                "--seed",
                "100",
            ],
            creates=path,
            log=recipe,
        )

    # 4. Calibrate the pair's predictor on the real system.
    calibrated = runs / "cartpole-eva.ckpt"
    run(
        [
            "calibrate",
            str(eva),
            "--suite",
            real_suite,
            "--transfer-from",
            sim_suite,
            "--policies",
            *map(str, pool),
            "--out",
            str(calibrated),
            "--overwrite",
        ],
        creates=calibrated,
        log=recipe,
    )

    # 5. Gate, verify in both worlds, report.
    candidates = {
        "EvA-RL pair (beta 0.01, 1.5M)": eva,
        "standard A2C (beta 0, 1.5M)": a2c,
        "weak: A2C 100k": weak,
        "middling: A2C 400k": middling,
    }
    rows = []
    for label, path in candidates.items():
        tag = path.parent.name + "-" + path.stem
        gate = report_of(
            ["assess", str(path), "--suite", real_suite, "--predictor", str(calibrated)], runs / f"assess-{tag}.json"
        )
        real = report_of(
            ["verify", str(path), "--suite", real_suite, "--episodes", "1000", "--predictor", str(calibrated)],
            runs / f"verify-real-{tag}.json",
        )
        sim = report_of(
            ["verify", str(path), "--suite", sim_suite, "--episodes", "1000", "--predictor", str(eva)],
            runs / f"verify-sim-{tag}.json",
        )
        rows.append((label, gate, real, sim))
    recipe += [
        f"evagate assess CANDIDATE --suite {real_suite} --predictor {calibrated}",
        f"evagate verify CANDIDATE --suite {real_suite} --episodes 1000 --predictor {calibrated}",
        f"evagate verify CANDIDATE --suite {sim_suite} --episodes 1000 --predictor {eva}",
    ]

    calibration = json.loads(
        subprocess.run(
            [sys.executable, "-m", "evagate", "inspect", str(calibrated)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )["calibration"]
    errors = [abs(p["value"] - p["predicted"]) for p in calibration["policies"]]
    lines = [
        "# Sim-to-real: trained and assessed in gymnax CartPole, deployed on gymnasium CartPole-v1",
        "",
        f"Made by `python benchmarks/sim_to_real.py{' --quick' if args.quick else ''}`, which ran these commands "
        "(each skipped when its output existed):",
        "",
        "```bash",
        *recipe,
        "```",
        "",
        f"Calibration on the real system: {len(errors)} held-out policies, mean |J - J_hat| "
        f"{sum(errors) / len(errors):.3f}, max {max(errors):.3f}.",
        "",
        "| candidate | J_hat | lemma-3.2 interval | conformal interval | verdict (exit) | failed criteria | "
        "J real (gymnasium) | J sim (gymnax) | real covered |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, gate, real, sim in rows:
        e = gate["estimate"]
        lemma, conformal = e["lemma"], e["conformal"]
        lines.append(
            f"| {label} | {e['j_hat']:.2f} | [{lemma['lower']:.2f}, {lemma['upper']:.2f}] | "
            f"[{conformal['lower']:.2f}, {conformal['upper']:.2f}] | {gate['verdict']} ({gate['exit_code']}) | "
            f"{', '.join(c['name'] for c in gate['criteria'] if not c['passed']) or '-'} | "
            f"{real['j_mc']:.2f} ± {real['j_mc_se']:.2f} | {sim['j_mc']:.2f} ± {sim['j_mc_se']:.2f} | "
            f"{real['covered']} |"
        )
    lines += [
        "",
        f"Gate: suite `{real_suite}`, threshold {rows[0][1]['gate']['threshold']}, rule "
        f"{rows[0][1]['gate']['rule']}, interval {rows[0][1]['gate']['interval']}; J is the discounted "
        "return (gamma 0.99) over 500 steps, from 1000 Monte Carlo episodes.",
    ]
    target = (ROOT / runs if args.quick else RESULTS) / "sim-to-real.md"
    write_text(target, "\n".join(lines) + "\n")
    print(f"wrote {target}")
    if not args.quick:
        shipped = ROOT / "policies" / "cartpole"
        shipped.mkdir(exist_ok=True)
        for src, name in ((calibrated, "cartpole-eva.ckpt"), (a2c, "cartpole-a2c.ckpt"), (weak, "cartpole-weak.ckpt")):
            minatar.ship_bundle(ROOT / src, shipped / name)
        print(f"copied the calibrated pair and two candidates to {shipped.relative_to(ROOT)}/")


if __name__ == "__main__":
    main()
