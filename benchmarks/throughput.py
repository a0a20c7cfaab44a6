"""Training throughput on one config, measured side by side in one run (the benchmark).

    python benchmarks/throughput.py [--env gymnax:Asterix-MinAtar ...] [--updates 20] [--repeats 3]

Each case runs in its own process (so peak RSS is its own): raw environment stepping with random
actions (the same batch: 64 envs x 100 steps, automatic resets), a PureJaxRL-style reference A2C
written in this file (`reference_a2c`: the same network, loss and optimizer in one small jitted
update, a floor), the reference with PureJaxRL's episode statistics (what its `LogWrapper` keeps
each step and its `ppo.py` returns as the metric), A2C (beta = 0, no predictor updates: nothing
reads the predictor's data, so `TrainConfig.keeps_predictor_data` leaves out the assessment
rollouts, pairs, buffer and predictor error, the same program as `track_predictor` False, as a zoo
trains), A2C with the co-learned predictor (beta = 0), EvA-RL (beta = 0.01, co-learned), and
EvA-RL with the predictor fitted on every 10th update only (`train --predictor-every 10`, not the
paper's setting). Each evagate case is compiled as `evagate train` compiles it
(`TrainFns.compiler_options`: on CPU, single-threaded Eigen for an update that runs the predictor;
the state donated, so XLA updates it in place). The reference's carry is donated too, as
PureJaxRL's scan over updates keeps it in place.
The cases are interleaved `--repeats` times (every case in turn, then again), so a slow minute of
the machine falls on every case alike; each case's median is reported, beside its range.
Across processes the same case's speed drifts (up to 1.4x within minutes on the 2-core CPU), so the
ratios the targets name are also measured paired: both updates compiled in one process and timed
in alternating chunks (`paired_ratio`), the median of the rounds' ratios.
Beside the times, XLA's cost analysis of each A2C case's compiled update (MFLOP, bytes accessed)
says how much work each does. Prints env-steps/s (after compilation), peak RSS, and the ratios beside their targets
(EvA-RL >= 0.85x A2C; A2C >= 1.0x the reference and >= 0.33x raw), and writes
benchmarks/results/throughput.md (Asterix and Breakout unless --env is given).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS as RESULTS_DIR  # noqa: E402
from _common import alternating_seconds, timed, write_text  # noqa: E402

RESULTS = RESULTS_DIR / "throughput.md"
A2C = "A2C (beta 0, no predictor: no assessment, pairs or buffer)"
REFERENCE = "reference A2C (PureJaxRL-style, in this file)"
EVA = "EvA-RL (beta 0.01, co-learned)"
LOGGED = "reference A2C + PureJaxRL's episode statistics (its LogWrapper)"
CASES = {
    "raw stepping": None,
    REFERENCE: "reference",
    LOGGED: "reference with episode statistics",
    A2C: dict(beta=0.0, predictor_updates=0),
    "A2C (beta 0, co-learned predictor)": dict(beta=0.0),
    EVA: dict(beta=0.01),
}
EVERY_10 = "EvA-RL, predictor fitted every 10th update"
CASES[EVERY_10] = dict(beta=0.01, predictor_every=10)  # not the paper's setting: train --predictor-every 10


def reference_a2c(env, env_params, config, episode_statistics: bool = False):
    """A2C as PureJaxRL writes it, as a floor: the same network (evagate's MinAtar actor-critic),
    loss (advantages standardized, value 0.5, entropy 0.01, GAE 0.95, gamma 0.99) and optimizer
    (clip 0.5, Adam 5e-3), 64 envs x 100 steps with automatic resets, in one small jitted update,
    and nothing else: no episode bookkeeping, pairing, assessment or metrics. With
    `episode_statistics`, each step also keeps what PureJaxRL's `LogWrapper` keeps (each env's
    running return and length, those of its last finished episode) and the update returns them
    for every step, as PureJaxRL's `ppo.py` returns its trajectory's info as the update's metric
    (its counters float32, and no global step counter: nothing that changes its speed)."""
    import jax
    import jax.numpy as jnp
    import optax

    from evagate.nets.policy import CategoricalMLPPolicy

    n, t = config.num_envs, config.num_steps
    limited = env.with_time_limit(env_params, config.deployment_horizon)
    policy = CategoricalMLPPolicy(env.observation_shape, env.action_space.n)
    tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr, eps=1e-5))
    params = policy.init(jax.random.PRNGKey(0))
    obs, state = jax.vmap(lambda k: env.reset(k, limited))(jax.random.split(jax.random.PRNGKey(1), n))
    # running return and length, last finished return and length (four buffers: the carry is donated)
    statistics0 = tuple(jnp.zeros(n, jnp.float32) for _ in range(4))

    def log_step(statistics, reward, done):
        returns, lengths, finished_returns, finished_lengths = statistics
        returns, lengths, done = returns + reward, lengths + 1, done.astype(jnp.float32)
        kept = (
            returns * (1 - done),
            lengths * (1 - done),
            finished_returns * (1 - done) + returns * done,
            finished_lengths * (1 - done) + lengths * done,
        )
        return kept, {
            "returned_episode_returns": kept[2],
            "returned_episode_lengths": kept[3],
            "returned_episode": done,
        }

    def env_step(carry, key):
        params, obs, state, statistics = carry
        act_key, step_key, reset_key = jax.random.split(key, 3)
        logits, value = policy.logits_and_value(params, obs)
        action = jax.random.categorical(act_key, logits)
        out = jax.vmap(lambda k, s, a: env.step(k, s, a, limited))(jax.random.split(step_key, n), state, action)
        reset_obs, reset_state = jax.vmap(lambda k: env.reset(k, limited))(jax.random.split(reset_key, n))
        done = out.terminated | out.truncated
        pick = lambda r, s: jnp.where(done.reshape(done.shape + (1,) * (s.ndim - 1)), r, s)
        next_obs = pick(reset_obs, out.obs)
        next_state = jax.tree_util.tree_map(pick, reset_state, out.state)
        info = {}
        if episode_statistics:
            statistics, info = log_step(statistics, out.reward, done)
        return (params, next_obs, next_state, statistics), (obs, action, out.reward, out.terminated, done, value, info)

    def update(carry):
        params, opt, obs, state, statistics, key = carry
        key, rollout_key = jax.random.split(key)
        (_, obs, state, statistics), (b_obs, b_act, b_rew, b_term, b_done, b_val, info) = jax.lax.scan(
            env_step, (params, obs, state, statistics), jax.random.split(rollout_key, t)
        )
        last_value = policy.value(params, obs)

        def gae(next_, x):
            advantage, next_value = next_
            reward, terminated, done, value = x
            delta = reward + config.gamma * next_value * (1 - terminated) - value
            advantage = delta + config.gamma * config.gae_lambda * (1 - done) * advantage
            return (advantage, value), advantage

        _, advantages = jax.lax.scan(gae, (jnp.zeros(n), last_value), (b_rew, b_term, b_done, b_val), reverse=True)
        targets = advantages + b_val

        def loss(p):
            log_prob, entropy, value = policy.evaluate(p, b_obs, b_act)
            adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
            return (
                -(log_prob * adv).mean()
                + config.vf_coef * ((value - targets) ** 2).mean()
                - config.ent_coef * entropy.mean()
            )

        grads = jax.grad(loss)(params)
        updates, opt = tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), opt, obs, state, statistics, key), info

    step = jax.jit(update, donate_argnums=0)  # in place, as PureJaxRL's scan over updates runs it
    return step, (params, tx.init(params), obs, state, statistics0, jax.random.PRNGKey(2))


def build_step(env_id: str, case: str):
    """`case`'s jitted update on `env_id` -> (step(carry) -> (carry, ...), carry), compiled and warmed."""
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
    if CASES[case] in ("reference", "reference with episode statistics"):
        step, carry = reference_a2c(env, params, config, episode_statistics=CASES[case] != "reference")
    elif CASES[case] is None:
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
        # as `evagate train` compiles it: its XLA options, the state donated
        update = jax.jit(fns.update, compiler_options=fns.compiler_options, donate_argnums=0)
        carry = jax.jit(fns.init)(jax.random.PRNGKey(0))
        step = update
    carry = jax.block_until_ready(step(carry))[0]  # compile and warm up
    return step, carry


# The A2C updates whose work XLA's cost analysis compares (the same network, loss and batch).
COSTED = (REFERENCE, LOGGED, A2C)


def update_costs(env_id: str) -> dict:
    """XLA's cost analysis of one compiled update of each COSTED case -> {case: (MFLOP, MB accessed)}."""
    costs = {}
    for case in COSTED:
        step, carry = build_step(env_id, case)
        analysis = step.lower(carry).compile().cost_analysis()
        analysis = analysis[0] if isinstance(analysis, list) else analysis
        costs[case] = (analysis.get("flops", 0.0) / 1e6, analysis.get("bytes accessed", 0.0) / 1e6)
    return costs


def measure(env_id: str, case: str, updates: int) -> dict:
    from evagate.train.config import TrainConfig

    config = TrainConfig()
    step, carry = build_step(env_id, case)
    _, elapsed = timed(step, carry, updates)
    return {
        "steps_per_s": updates * config.num_envs * config.num_steps / elapsed,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


# The ratios the targets name, each measured in one process by alternating short chunks of the two
# updates, so that a slow minute of the machine falls on both alike (across processes the same case's
# speed varied by up to 1.4x within minutes here).
PAIRS = (
    (A2C, REFERENCE),
    (A2C, LOGGED),
    (EVA, A2C),
    (EVERY_10, A2C),
    (A2C, "raw stepping"),
)
PAIR_ROUNDS, PAIR_CHUNK = 20, 8
PAIR_TARGETS = {PAIRS[0]: ">= 1.0", PAIRS[2]: ">= 0.85", PAIRS[4]: ">= 0.33"}


def paired_ratio(env_id: str, case: str, other: str) -> dict:
    """speed(case) / speed(other), both compiled in this process and timed in alternating chunks of
    PAIR_CHUNK updates (the order swapped every round) -> the median and range of the rounds' ratios."""
    seconds = alternating_seconds({name: build_step(env_id, name) for name in (case, other)}, PAIR_ROUNDS, PAIR_CHUNK)
    ratios = [o / c for o, c in zip(seconds[other], seconds[case], strict=True)]  # equal work: time ratio = speed ratio
    return {"median": statistics.median(ratios), "low": min(ratios), "high": max(ratios)}


def env_section(env_id: str, updates: int, repeats: int) -> list[str]:
    """Every case on one env, interleaved `repeats` times -> the env's section of the report."""
    runs: dict[str, list[dict]] = {case: [] for case in CASES}
    for repeat in range(repeats):
        for case in CASES:
            out = subprocess.run(
                [sys.executable, __file__, "--env", env_id, "--updates", str(updates), "--case", case],
                capture_output=True,
                text=True,
                stdin=subprocess.DEVNULL,
                check=True,
            )
            runs[case].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"{env_id} [{repeat + 1}/{repeats}] {case:46s} {runs[case][-1]['steps_per_s']:>10,.0f} steps/s")
    results = {
        case: {
            "steps_per_s": statistics.median(r["steps_per_s"] for r in rs),
            "low": min(r["steps_per_s"] for r in rs),
            "high": max(r["steps_per_s"] for r in rs),
            "peak_rss_mb": max(r["peak_rss_mb"] for r in rs),
        }
        for case, rs in runs.items()
    }
    raw = results["raw stepping"]["steps_per_s"]
    reference = results[REFERENCE]["steps_per_s"]
    logged = results[LOGGED]["steps_per_s"]
    a2c = results[A2C]["steps_per_s"]
    eva = results[EVA]["steps_per_s"]
    every = results[EVERY_10]["steps_per_s"]
    ratios = (
        "From these separate processes (the machine's drift falls on them unevenly; the paired ratios"
        f" below are the measure): EvA-RL / A2C = {eva / a2c:.2f} (target >= 0.85; fitted every 10th update: {every / a2c:.2f}); "
        f"A2C / reference A2C = {a2c / reference:.2f} (target >= 1.0); "
        f"A2C / raw stepping = {a2c / raw:.2f} (target >= 0.33); "
        f"A2C / the reference with episode statistics = {a2c / logged:.2f}."
    )
    print(ratios)
    paired = []
    for index, (case, other) in enumerate(PAIRS):
        out = subprocess.run(
            [sys.executable, __file__, "--env", env_id, "--pair", str(index)],
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
            check=True,
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        target = PAIR_TARGETS.get((case, other), "-")
        paired.append(f"| {case} / {other} | {r['median']:.2f} | {r['low']:.2f} - {r['high']:.2f} | {target} |")
        print(f"{env_id} paired: {case} / {other} = {r['median']:.2f} ({r['low']:.2f} - {r['high']:.2f})")
    out = subprocess.run(
        [sys.executable, __file__, "--env", env_id, "--costs"],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        check=True,
    )
    costs = json.loads(out.stdout.strip().splitlines()[-1])
    return [
        f"## {env_id}",
        "",
        "| case | env-steps/s (median) | range | peak RSS (MB) |",
        "| --- | ---: | ---: | ---: |",
        *[
            f"| {case} | {r['steps_per_s']:,.0f} | {r['low']:,.0f} - {r['high']:,.0f} | {r['peak_rss_mb']:.0f} |"
            for case, r in results.items()
        ],
        "",
        ratios,
        "",
        f"The same ratios paired in one process ({PAIR_ROUNDS} rounds of {PAIR_CHUNK} updates of each, alternating):",
        "",
        "| ratio | median | range of the rounds | target |",
        "| --- | ---: | ---: | ---: |",
        *paired,
        "",
        "The work of one A2C update, from XLA's cost analysis of the compiled program:",
        "",
        "| case | MFLOP | MB accessed |",
        "| --- | ---: | ---: |",
        *[f"| {case} | {flops:,.0f} | {mb:,.1f} |" for case, (flops, mb) in costs.items()],
        "",
    ]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", action="append", help="repeatable; default: Asterix and Breakout")
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--pair", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--costs", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    envs = args.env or ["gymnax:Asterix-MinAtar", "gymnax:Breakout-MinAtar"]
    if args.case:
        print(json.dumps(measure(envs[0], args.case, args.updates)))
        return
    if args.costs:
        print(json.dumps(update_costs(envs[0])))
        return
    if args.pair is not None:
        print(json.dumps(paired_ratio(envs[0], *PAIRS[args.pair])))
        return
    command = " ".join(
        ["python benchmarks/throughput.py", *(f"--env {e}" for e in envs), f"--updates {args.updates}"]
        + [f"--repeats {args.repeats}"]
    )
    lines = [
        f"# Training throughput: 64 envs x 100 steps, {args.updates} timed updates per case",
        "",
        f"Command: `{command}` (2-core CPU, nothing else running). The cases ran interleaved, each in its"
        " own process; the median of the repeats, and their range.",
        "",
    ]
    for env_id in envs:
        lines += env_section(env_id, args.updates, args.repeats)
    write_text(RESULTS, "\n".join(lines))


if __name__ == "__main__":
    main()
