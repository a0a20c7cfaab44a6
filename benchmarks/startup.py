"""How fast the gate answers: wall time of `evagate assess` on a shipped MinAtar pair with
an empty compilation cache (cold) and with the cache the cold run filled (warm), beside the bare
`python -c "import jax, gymnax"` that any JAX gate pays, and `evagate suite validate` (which starts
no JAX), all in one run, as separate processes.

    python benchmarks/startup.py [--game asterix] [--repeats 3]

Target: warm assess <= 1.5x the bare import. Writes benchmarks/results/startup.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402


def timed(command: list[str], env: dict[str, str]) -> float:
    started = time.perf_counter()
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    elapsed = time.perf_counter() - started
    if result.returncode not in (0, 1):  # PASS or FAIL are both answers
        raise SystemExit(f"{' '.join(command)} failed ({result.returncode}): {result.stderr[-2000:]}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="asterix")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    assess = [
        sys.executable,
        "-m",
        "evagate",
        "assess",
        f"policies/minatar/{args.game}-eva.ckpt",
        "--suite",
        f"suites/{args.game}.yaml",
    ]
    bare = [sys.executable, "-c", "import jax, gymnax"]
    validate = [sys.executable, "-m", "evagate", "suite", "validate", f"suites/{args.game}.yaml"]
    times: dict[str, list[float]] = {
        "bare import": [],
        "assess, cold cache": [],
        "assess, warm cache": [],
        "assess --no-cache": [],
        "suite validate": [],
    }
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "EVAGATE_CACHE_DIR": cache}
            times["bare import"].append(timed(bare, env))
            times["assess, cold cache"].append(timed(assess, env))
            times["assess, warm cache"].append(timed(assess, env))
            times["assess --no-cache"].append(timed([*assess[:3], "--no-cache", *assess[3:]], env))
            times["suite validate"].append(timed(validate, env))
    bare_s = statistics.median(times["bare import"])
    lines = [
        "# Start-up: how fast the gate answers",
        "",
        f"Command: `python benchmarks/startup.py --game {args.game} --repeats {args.repeats}` (2-core CPU, nothing else",
        "running). Each is a fresh process; the cache is a new empty folder per repeat, filled by its cold run.",
        f"`evagate assess policies/minatar/{args.game}-eva.ckpt --suite suites/{args.game}.yaml`; "
        f"`evagate suite validate suites/{args.game}.yaml`.",
        "",
        "| what | median wall time (s) | runs | / bare import |",
        "| --- | --- | --- | --- |",
    ]
    for name, values in times.items():
        median = statistics.median(values)
        lines.append(f"| {name} | {median:.2f} | {', '.join(f'{v:.2f}' for v in values)} | {median / bare_s:.2f} |")
    warm_ratio = statistics.median(times["assess, warm cache"]) / bare_s
    lines += ["", f"Target: warm assess <= 1.5x the bare import; measured {warm_ratio:.2f}x.", ""]
    write_text(RESULTS / "startup.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
