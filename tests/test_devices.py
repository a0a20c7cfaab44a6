"""`evagate train --devices N`: seeds (or, for one seed, its environments) sharded over two CPU
devices give the single-device run's episodes exactly, its losses to 1e-4 and its weights to 1e-5
(XLA compiles a one-seed per-device program, which rounds differently from the two-seed one, as a
lone seed does against vmapped seeds in test_train.py). JAX fixes its device count when it starts,
so the two-device process is a subprocess; it inherits the tests' XLA flags."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import ROOT

SCRIPT = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import jax, numpy as np
    assert len(jax.devices()) == 2, jax.devices()
    from evagate.bundle import load_bundle
    from evagate.errors import InputError
    from evagate.evaluation.measure import SuiteContext
    from evagate.suite import load_suite
    from evagate.train.driver import TrainSpec, config_for_suite, run_training

    # The jittable gridworld and a one-layer predictor: the claim is about sharding, and a small
    # program compiles fast.
    ctx = SuiteContext.build(load_suite("tests/assets/gridworld_npz.yaml"))
    config = config_for_suite(ctx, num_envs=16, num_steps=16, total_timesteps=16 * 16 * 12, beta=0.01,
                              warmup_samples=64, predictor_batch=32, buffer_policies=8, episodes_per_policy=16,
                              predictor_layers=1)
    spec = TrainSpec(config=config, seed=0, num_seeds=2, checkpoint_every=6)
    out = Path(sys.argv[1])
    result = {}
    for devices in (1, 2):
        bundles = run_training(spec, ctx, out / f"d{devices}", devices=devices)
        result[devices] = [load_bundle(b) for b in bundles]
        rows = (out / f"d{devices}" / "metrics.jsonl").read_text()
        result[f"rows{devices}"] = rows
    def weights(bundle):
        # An attention key bias adds q.b to every key's logit alike, so the softmax ignores it: its
        # gradient is rounding noise, which Adam scales up to full steps. It is left out of the gap.
        leaves = jax.tree_util.tree_flatten_with_path((bundle.policy_params, bundle.predictor_params))[0]
        return [np.asarray(x, np.float64) for path, x in leaves
                if not jax.tree_util.keystr(path).endswith("['key']['bias']")]
    param_gap = max(float(np.abs(x - y).max())
                    for a, b in zip(result[1], result[2]) for x, y in zip(weights(a), weights(b)))
    rows1, rows2 = ([json.loads(line) for line in result[f"rows{d}"].splitlines()] for d in (1, 2))
    # One seed on two devices: its 16 environments are split, 8 per device. Its single-device
    # reference is seed 0 of the two-seed run (a vmapped seed gives its lone run: test_train.py).
    one = TrainSpec(config=config, seed=0, num_seeds=1, checkpoint_every=6)
    run_training(one, ctx, out / "one-d2", devices=2)
    env_rows = {1: [row for row in rows1 if row["seed"] == 0],
                2: [json.loads(line) for line in (out / "one-d2" / "metrics.jsonl").read_text().splitlines()]}
    # Programs compiled per jitted update: on devices, its outputs keep the inputs' layout, so the
    # update compiles once and runs in place.
    from evagate.train import driver
    compiles = [[key[1][1] is not None, jitted._cache_size()]
                for _, chunks in driver._COMPILED.values() for key, jitted in chunks.items()]
    try:
        run_training(TrainSpec(config=config, seed=0, num_seeds=3), ctx, out / "odd", devices=2)
        refused = ""
    except InputError as exc:
        refused = exc.one_line()
    print(json.dumps({"param_gap": param_gap,
                      "returns": [[r["episodic_return"] for r in rows] for rows in (rows1, rows2)],
                      "losses": [[r["loss"] for r in rows] for rows in (rows1, rows2)],
                      "penalty_active": any(r["penalty_active"] for r in rows2), "refused": refused,
                      "env_returns": [[r["episodic_return"] for r in env_rows[d]] for d in (1, 2)],
                      "env_losses": [[r["loss"] for r in env_rows[d]] for d in (1, 2)], "compiles": compiles}))
""")


@pytest.mark.slow
def test_two_cpu_devices_give_the_single_device_run(tmp_path):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    import json

    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    single, sharded = outcome["returns"]
    assert single == sharded and len(single) == 2 * 12 and outcome["penalty_active"]
    np.testing.assert_allclose(outcome["losses"][1], outcome["losses"][0], rtol=1e-4, atol=1e-6)
    # Every weight but the attention key biases (left out: see the script) agrees to rounding
    # (measured: 1.5e-7 with the tests' XLA flags, 2.2e-7 with XLA's defaults).
    assert outcome["param_gap"] < 1e-5, outcome["param_gap"]
    assert "cannot be split evenly over 2 devices" in outcome["refused"]
    # Seeds split, and one seed's environments split: each sharded update compiled exactly once.
    assert sorted(count for sharded, count in outcome["compiles"] if sharded) == [1, 1], outcome["compiles"]
    # Environments split over the devices: XLA partitions the update, and the losses agree to 1e-4.
    env_single, env_sharded = outcome["env_returns"]
    assert env_single == env_sharded and len(env_single) == 12
    np.testing.assert_allclose(outcome["env_losses"][1], outcome["env_losses"][0], rtol=1e-4, atol=1e-6)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_one_sharded_run_together(tmp_path):
    """`evagate train --coordinator ... --num-processes 2 --process-id I`, two local processes on
    loopback, one CPU device each: one run of two seeds, written by process 0, with the episodes of
    the same run trained by one process."""
    import json

    # The jittable gridworld, three updates of 16 envs x 100 steps: they never reach the predictor's
    # warm-up, so the penalty could not act; beta 0 leaves it out of the program and a one-layer
    # predictor shortens it, which compiles faster (the sharded penalty is the test above's).
    common = [
        "-m",
        "evagate",
        "--no-cache",
        "train",
        "--suite",
        "tests/assets/gridworld_npz.yaml",
        "--envs",
        "16",
        "--steps",
        "4800",
        "--seeds",
        "2",
        "--beta",
        "0",
        "--predictor-layers",
        "1",
        "--checkpoint-every",
        "3",
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    port = _free_port()
    workers = [
        subprocess.Popen(
            [
                sys.executable,
                *common,
                "--out",
                str(tmp_path / "multi"),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [worker.communicate(timeout=600) for worker in workers]
    for worker, (_, err) in zip(workers, outputs, strict=False):
        assert worker.returncode == 0, err[-3000:]
    assert "wrote" in outputs[0][0] and "wrote" not in outputs[1][0]  # process 0 writes, 1 stays quiet
    alone = subprocess.run(
        [sys.executable, *common, "--out", str(tmp_path / "alone")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert alone.returncode == 0, alone.stderr[-3000:]

    def rows(name):
        return [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    multi, single = rows("multi"), rows("alone")
    assert len(multi) == len(single) == 2 * 3 and {r["seed"] for r in multi} == {0, 1}
    assert [r["episodic_return"] for r in multi] == [r["episodic_return"] for r in single]
    np.testing.assert_allclose([r["loss"] for r in multi], [r["loss"] for r in single], rtol=1e-4, atol=1e-6)
    assert (tmp_path / "multi" / "seed-0.ckpt").is_dir() and (tmp_path / "multi" / "seed-1.ckpt").is_dir()
    from evagate.bundle import load_bundle

    assert load_bundle(tmp_path / "multi" / "seed-0.ckpt").predictor.config()["num_layers"] == 1  # --predictor-layers
