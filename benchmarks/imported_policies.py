"""Environment steps per second of an imported policy on its two paths, side by side in one run:
the same Stable-Baselines3 CartPole network (`tests/assets/sb3_cartpole/sb3-cartpole.onnx`)
converted to the native `layered-categorical` kind, and kept as an ONNX graph run by onnxruntime
(`--keep-graph`), each in gymnax's jitted CartPole (the graph through `jax.pure_callback`) and in
gymnasium's host loop:

    python benchmarks/imported_policies.py [--episodes 256] [--repeats 3]

Each measurement is one `measure_deployment` (500-step episodes, the suite's horizon) after a
warm-up call that compiles; steps/s counts every step of every episode, including the masked ones
after an episode ended (the jitted rollout computes them too). Writes
benchmarks/results/imported-policies.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

GRAPH = ROOT / "tests" / "assets" / "sb3_cartpole" / "sb3-cartpole.onnx"
SUITES = {"gymnax (jitted)": "cartpole.yaml", "gymnasium (host loop)": "cartpole-real.yaml"}


def main() -> None:
    import tempfile

    import jax
    import numpy as np

    from evagate.api import suite_context
    from evagate.evaluation.measure import measure_deployment
    from evagate.importing.onnx_graph import import_onnx

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp())
    rows = []
    for label, suite in SUITES.items():
        ctx = suite_context(ROOT / "suites" / suite)
        env = ctx.loaded.suite.deployment.env
        horizon = ctx.loaded.suite.deployment.horizon
        bundles = {
            path: import_onnx(GRAPH, env=env, out=folder / f"{suite}-{path}.ckpt", deterministic=True, keep_graph=keep)
            for path, keep in (("native", False), ("onnxruntime", True))
        }
        rates: dict[str, list[float]] = {path: [] for path in bundles}
        for bundle in bundles.values():
            measure_deployment(bundle, ctx, jax.random.PRNGKey(0), args.episodes)  # compiles
        for repeat in range(args.repeats):  # interleaved, so both paths see the same machine
            for path, bundle in bundles.items():
                started = time.perf_counter()
                sample = measure_deployment(bundle, ctx, jax.random.PRNGKey(1 + repeat), args.episodes)
                rates[path].append(args.episodes * horizon / (time.perf_counter() - started))
                print(f"{label} {path}: J {sample.value:.2f}, {rates[path][-1]:,.0f} steps/s", flush=True)
        native, host = np.median(rates["native"]), np.median(rates["onnxruntime"])
        rows.append(f"| {label} | {native:,.0f} | {host:,.0f} | {host / native:.3f} |")
    lines = [
        "# Imported policies: native kind against onnxruntime",
        "",
        f"Command: `python benchmarks/imported_policies.py --episodes {args.episodes} --repeats {args.repeats}` "
        "(2-core CPU, nothing else running).",
        "",
        "Environment steps per second (median of the repeats) of one deployment measurement of "
        f"{args.episodes} 500-step episodes, the same Stable-Baselines3 network on both paths.",
        "",
        "| environment | native `layered-categorical` | ONNX graph via onnxruntime | onnxruntime / native |",
        "| --- | ---: | ---: | ---: |",
        *rows,
        "",
    ]
    path = RESULTS / "imported-policies.md"
    write_text(path, "\n".join(lines))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
