"""Training throughput on 1 and 2 devices, and peak memory, measured side by side in one run.

    python benchmarks/devices.py [--game asterix] [--seeds 2] [--updates 60] [--five-seeds]

Each configuration trains in its own process (JAX fixes its device count at start-up; this 2-core
CPU is split into two XLA host devices with `--xla_force_host_platform_device_count=2`): EvA-RL
(beta 0.01, co-learned, the paper's 64 envs x 100 steps) for `--updates` updates after one warm-up
chunk that absorbs compilation. It reports env-steps/s over all seeds, the process's peak RSS and its RSS at the last checkpoint.
`--five-seeds` adds the target run, 5 vmapped seeds on one device, and extrapolates it to
5 x 10M steps (target: <= 12 minutes within 2 GB). Writes benchmarks/results/devices.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

WORKER = """
import json, resource, sys, time
from pathlib import Path
import jax
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.driver import TrainSpec, config_for_suite, run_training

game, seeds, devices, updates, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5])
ctx = SuiteContext.build(load_suite(f"suites/{game}.yaml"))
warmup = 5
config = config_for_suite(ctx, beta=0.01, total_timesteps=64 * 100 * (warmup + updates))
spec = TrainSpec(config=config, seed=0, num_seeds=seeds, checkpoint_every=warmup)
def resident_mb():
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmRSS")) / 1024
marks = []  # (updates done, time, RSS) at every checkpoint; the first chunk holds the compilation
run_training(spec, ctx, out, devices=devices,
             on_progress=lambda done, total, rows: marks.append((done, time.perf_counter(), resident_mb())))
(first_done, first_t, _), (last_done, last_t, resident) = marks[0], marks[-1]
elapsed = last_t - first_t
steps = (last_done - first_done) * config.num_envs * config.num_steps * seeds
print(json.dumps({"steps_per_s": steps / elapsed, "elapsed_s": elapsed,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "last_checkpoint_rss_mb": resident,
                  "devices": len(jax.devices())}))
"""


def measure(game: str, seeds: int, devices: int, updates: int) -> dict:
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    with tempfile.TemporaryDirectory() as out:
        result = subprocess.run(
            [sys.executable, "-c", WORKER, game, str(seeds), str(devices), str(updates), str(Path(out) / "run")],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
    if result.returncode != 0:
        raise SystemExit(result.stderr[-3000:])
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="asterix")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--five-seeds", action="store_true")
    args = parser.parse_args()
    rows = [(f"{args.seeds} seeds, {d} device(s)", measure(args.game, args.seeds, d, args.updates)) for d in (1, 2)]
    if args.five_seeds:
        rows.append(("5 seeds, 1 device", measure(args.game, 5, 1, args.updates)))
    base = rows[0][1]["steps_per_s"]
    lines = [
        "# Training throughput on 1 and 2 devices, and peak memory",
        "",
        f"Command: `python benchmarks/devices.py --game {args.game} --seeds {args.seeds} --updates {args.updates}"
        f"{' --five-seeds' if args.five_seeds else ''}` (2-core CPU split into two XLA host devices).",
        "EvA-RL, beta 0.01, co-learned predictor, 64 envs x 100 steps; timed from the end of the first 5-update",
        "chunk (which holds the compilation) to the last checkpoint, checkpoints included.",
        "",
        "Peak RSS is set by the update's compilation; the RSS at the last checkpoint is what training holds",
        "once the compiler's freed memory is returned.",
        "",
        "| run | env-steps/s (all seeds) | / first row | peak RSS (MB) | RSS at the last checkpoint (MB) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, row in rows:
        lines.append(
            f"| {name} | {row['steps_per_s']:,.0f} | {row['steps_per_s'] / base:.2f} | {row['peak_rss_mb']:,.0f} "
            f"| {row['last_checkpoint_rss_mb']:,.0f} |"
        )
    if args.five_seeds:
        five = rows[-1][1]
        minutes = 5 * 10_000_000 / five["steps_per_s"] / 60
        lines += [
            "",
            f"5 seeds x 10M steps at that rate: {minutes:.0f} minutes (target <= 12), peak RSS "
            f"{five['peak_rss_mb']:,.0f} MB (target <= 2048).",
        ]
    write_text(RESULTS / "devices.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
