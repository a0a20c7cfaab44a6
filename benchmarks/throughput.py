"""Training throughput on one config, measured side by side in one run (the benchmark).

    python benchmarks/throughput.py [--env gymnax:Asterix-MinAtar] [--updates 20]

Each case runs in its own process (so peak RSS is its own): raw environment stepping with random
actions (the same batch: 64 envs x 100 steps, automatic resets), A2C (beta = 0, no predictor
updates), A2C with the co-learned predictor (beta = 0), and EvA-RL (beta = 0.01, co-learned).
Prints env-steps/s (after compilation), peak RSS, and the ratios the issue sets targets for
(EvA-RL >= 0.85x A2C; A2C >= 0.33x raw), and writes benchmarks/results/throughput.md.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS as RESULTS_DIR  # noqa: E402
from _common import write_text  # noqa: E402

RESULTS = RESULTS_DIR / "throughput.md"
CASES = {
    "raw stepping": None,
    "A2C (beta 0, no predictor)": dict(beta=0.0, predictor_updates=0),
    "A2C (beta 0, co-learned predictor)": dict(beta=0.0),
    "EvA-RL (beta 0.01, co-learned)": dict(beta=0.01),
}


def measure(env_id: str, case: str, updates: int) -> dict:
    import jax
    import jax.numpy as jnp

    from evagate.envs.registry import make_env
    from evagate.train.config import TrainConfig
    from evagate.train.eva_a2c import make_train

    env = make_env(env_id)
    params = env.default_params()
    _, states = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(jax.random.PRNGKey(0), 5))
    config = TrainConfig()
    n, t = config.num_envs, config.num_steps
    if CASES[case] is None:
        limited = env.with_time_limit(params, config.deployment_horizon)

        def batch(carry, _):
            state, key = carry
            key, act_key, step_key, reset_key = jax.random.split(key, 4)
            actions = jax.random.randint(act_key, (n,), 0, env.action_space.n)
            out = jax.vmap(lambda k, s, a: env.step(k, s, a, limited))(jax.random.split(step_key, n), state, actions)
            _, reset_state = jax.vmap(lambda k: env.reset(k, limited))(jax.random.split(reset_key, n))
            done = out.terminated | out.truncated
            pick = lambda r, s: jnp.where(done.reshape(done.shape + (1,) * (s.ndim - 1)), r, s)
            return (jax.tree_util.tree_map(pick, reset_state, out.state), key), out.reward.sum()

        _, state0 = jax.vmap(lambda k: env.reset(k, limited))(jax.random.split(jax.random.PRNGKey(1), n))
        step = jax.jit(lambda c: jax.lax.scan(batch, c, None, length=t))
        carry = (state0, jax.random.PRNGKey(2))
    else:
        fns = make_train(TrainConfig(**CASES[case], warmup_samples=0), env, env, states)
        update = jax.jit(fns.update)
        carry = jax.jit(fns.init)(jax.random.PRNGKey(0))
        step = lambda c: update(c)
    carry = jax.block_until_ready(step(carry))[0]  # compile and warm up
    start = time.perf_counter()
    for _ in range(updates):
        carry = step(carry)[0]
    jax.block_until_ready(carry)
    elapsed = time.perf_counter() - start
    return {
        "steps_per_s": updates * n * t / elapsed,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="gymnax:Asterix-MinAtar")
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(measure(args.env, args.case, args.updates)))
        return
    results = {}
    for case in CASES:
        out = subprocess.run(
            [sys.executable, __file__, "--env", args.env, "--updates", str(args.updates), "--case", case],
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
            check=True,
        )
        results[case] = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{case:40s} {results[case]['steps_per_s']:>10,.0f} steps/s  {results[case]['peak_rss_mb']:>7.0f} MB")
    raw = results["raw stepping"]["steps_per_s"]
    a2c = results["A2C (beta 0, no predictor)"]["steps_per_s"]
    eva = results["EvA-RL (beta 0.01, co-learned)"]["steps_per_s"]
    print(f"EvA-RL / A2C = {eva / a2c:.2f} (target >= 0.85); A2C / raw = {a2c / raw:.2f} (target >= 0.33)")
    lines = [
        f"# Training throughput: {args.env}, 64 envs x 100 steps, {args.updates} timed updates per case",
        "",
        f"Command: `python benchmarks/throughput.py --env {args.env} --updates {args.updates}` (2-core CPU).",
        "",
        "| case | env-steps/s | peak RSS (MB) |",
        "| --- | ---: | ---: |",
        *[f"| {case} | {r['steps_per_s']:,.0f} | {r['peak_rss_mb']:.0f} |" for case, r in results.items()],
        "",
        f"EvA-RL / A2C = {eva / a2c:.2f} (target >= 0.85); A2C / raw stepping = {a2c / raw:.2f} (target >= 0.33).",
        "",
    ]
    write_text(RESULTS, "\n".join(lines))


if __name__ == "__main__":
    main()
