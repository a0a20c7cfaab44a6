"""Run by test_train in a fresh interpreter: two seeds vmapped, and the second seed alone.

Prints one JSON line: the per-seed metric rows of both runs. A subprocess because XLA:CPU
deadlocked on this 2-core machine when two vmapped seeds ran inside the pytest process."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

from evagate.measure import SuiteContext
from evagate.suite import load_suite
from evagate.training import TrainSpec, config_for_suite, run_training


def main(suite: str, out: str) -> None:
    ctx = SuiteContext.build(load_suite(Path(suite)))
    config = config_for_suite(ctx, num_envs=16, num_steps=32, total_timesteps=16 * 32 * 12, beta=0.01,
                              warmup_samples=64, predictor_batch=32, buffer_policies=8, episodes_per_policy=16,
                              penalty_starts=16)
    together = TrainSpec(config=config, seed=0, num_seeds=2, checkpoint_every=12)
    alone = replace(together, seed=1, num_seeds=1)
    rows = {}
    for name, spec in (("together", together), ("alone", alone)):
        run_training(spec, ctx, Path(out) / name)
        rows[name] = [json.loads(line) for line in (Path(out) / name / "metrics.jsonl").read_text().splitlines()]
    print(json.dumps(rows))


if __name__ == "__main__":
    main(*sys.argv[1:])
