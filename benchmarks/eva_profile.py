"""Where one EvA-RL update's time goes: each part of `update_step` jitted and timed on its own, on
the same warmed-up state, beside the whole update.

    python benchmarks/eva_profile.py [--env gymnax:Breakout-MinAtar] [--repeats 30]

Paper settings (`TrainConfig()`: 64 envs x 100 steps, beta 0.01, the co-learned appendix-B
predictor with 5 updates of batch 256 per policy update, 64 penalty starts, k start states from
`suites/ENV.yaml`). The state is warmed by 40 updates, so the buffer is past its warm-up and the
penalty and the predictor fit run. Each part is one jitted function of the state, called
`--repeats` times after a compiling call; the median is reported. Parts run alone lose the fusion
and scheduling XLA finds in the whole update, so they need not sum to it; their shares say where
the work is. Beside them a plain A2C update, and the arithmetic: XLA's FLOP count of A2C's gradient
and of one predictor step, the rate each runs at, and the EvA-RL / A2C ratio the fit's FLOPs allow.
Then inside one predictor step: its forward and backward passes, XLA:CPU's own time
per kind of operation (a `jax.profiler` trace), and one attention layer's gradient in four
formulations. Writes benchmarks/results/eva-profile.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT, write_text  # noqa: E402

SUITES = {"gymnax:Breakout-MinAtar": "breakout.yaml", "gymnax:Asterix-MinAtar": "asterix.yaml"}
# XLA options every part is compiled with: the training update's (`update_compiler_options`), or
# XLA's defaults with --xla-defaults.
COMPILER_OPTIONS: dict = {}


def jit(fn):
    import jax

    return jax.jit(fn, compiler_options=COMPILER_OPTIONS)


def timed(fn, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # compiles
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - started)
    return 1000 * statistics.median(times)


def timed_updates(update, state, repeats: int) -> float:
    """Median ms of `repeats` calls of a whole update that donates its state: each call gets the
    state the last one returned, as training runs it."""
    import jax

    state = jax.block_until_ready(update(state)[0])  # compiles
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        state = jax.block_until_ready(update(state)[0])
        times.append(time.perf_counter() - started)
    return 1000 * statistics.median(times)


def predictor_loss_at_fit_batch(parts, config):
    """The fit's loss at its batch size, on random data -> (loss(params), params)."""
    import jax
    import jax.numpy as jnp

    predictor, batch, k = parts.predictor, config.predictor_batch, parts.start_obs.shape[0]
    key = jax.random.PRNGKey(3)
    params = predictor.init(key)
    assess_obs = parts.start_obs  # shared by the batch, as training passes them
    returns = jax.random.normal(key, (batch, k))
    query = jax.random.normal(key, (batch, *parts.start_obs.shape[1:]))
    target = jax.random.normal(key, (batch,))

    def loss(p):
        return jnp.mean((predictor.batch_values(p, assess_obs, returns, query) - target) ** 2)

    return loss, params


def predictor_step_fn(parts, config):
    """One predictor step's forward and backward, jitted -> (fn, its arguments)."""
    import jax

    loss, params = predictor_loss_at_fit_batch(parts, config)
    return jit(jax.value_and_grad(loss)), (params,)


def flops(fn, args) -> float:
    """XLA's count of `fn`'s floating-point operations (its cost analysis; a loop's body counts once,
    so only loop-free functions are counted here)."""
    analysis = fn.lower(*args).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    return float(analysis["flops"])


def plain_a2c_update_ms(ctx, repeats: int) -> float:
    """One plain A2C update (`track_predictor` False: no assessment, pairs, buffer or predictor),
    compiled as `evagate train` compiles it."""
    import jax

    from evagate.train.config import TrainConfig
    from evagate.train.eva_a2c import make_train

    fns = make_train(
        TrainConfig(beta=0.0, co_learn=False, track_predictor=False), ctx.deployment, ctx.assessment, ctx.start_states
    )
    update = jax.jit(fns.update, compiler_options=fns.compiler_options, donate_argnums=0)
    state = jax.jit(fns.init)(jax.random.PRNGKey(0))
    for _ in range(3):
        state = update(state)[0]
    return timed_updates(update, state, repeats)


def predictor_step_parts(parts, config, repeats: int) -> dict[str, float]:
    """The predictor's forward pass and its gradient at the fit's batch, and one of its attention
    layers alone (flax's MultiHeadAttention at the same shapes)."""
    import flax.linen as nn
    import jax

    predictor, batch, k = parts.predictor, config.predictor_batch, parts.start_obs.shape[0]
    key = jax.random.PRNGKey(3)
    loss, params = predictor_loss_at_fit_batch(parts, config)
    tokens = jax.random.normal(key, (batch, 2 * k + 1, predictor.hidden_dim))
    attention = nn.MultiHeadAttention(num_heads=predictor.num_heads, qkv_features=predictor.hidden_dim)
    attention_params = attention.init(key, tokens)
    return {
        "forward": timed(jit(loss), (params,), repeats),
        "forward and backward (value_and_grad)": timed(jit(jax.value_and_grad(loss)), (params,), repeats),
        "one attention layer, forward": timed(jit(attention.apply), (attention_params, tokens), repeats),
        "one attention layer, gradient": timed(
            jit(jax.grad(lambda p, x: attention.apply(p, x).sum())), (attention_params, tokens), repeats
        ),
    }


def attention_variants(num_heads: int, hidden: int, batch: int, tokens: int, repeats: int) -> dict[str, float]:
    """One attention layer's gradient written four ways on the same parameters (flax's
    MultiHeadAttention's), each checked against flax's output: does another formulation of the
    tiny per-head products run faster on XLA:CPU?"""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import numpy as np

    head = hidden // num_heads
    key = jax.random.PRNGKey(5)
    x = jax.random.normal(key, (batch, tokens, hidden))
    layer = nn.MultiHeadAttention(num_heads=num_heads, qkv_features=hidden)
    params = layer.init(key, x)

    def project(p, x, name):  # [B, T, H, d]
        return jnp.einsum("btc,chd->bthd", x, p["params"][name]["kernel"]) + p["params"][name]["bias"]

    def output(p, o):  # [B, T, H, d] -> [B, T, hidden]
        return jnp.einsum("bthd,hdc->btc", o, p["params"]["out"]["kernel"]) + p["params"]["out"]["bias"]

    def einsum_heads(p, x):  # heads as a batch dimension of two batched products
        q, k, v = project(p, x, "query") / np.sqrt(head), project(p, x, "key"), project(p, x, "value")
        w = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k), axis=-1)
        return output(p, jnp.einsum("bhqk,bkhd->bqhd", w, v))

    def block_diagonal(p, x):  # every head in one product against block-diagonal keys and values
        q, k, v = project(p, x, "query") / np.sqrt(head), project(p, x, "key"), project(p, x, "value")
        eye = jnp.eye(num_heads)[None, :, None, :, None]
        blocks = lambda a: (a[:, None] * eye).reshape(batch, num_heads * tokens, hidden)
        logits = jnp.einsum("bqc,bmc->bqm", q.reshape(batch, tokens, hidden), blocks(k))
        w = jax.nn.softmax(logits.reshape(batch, tokens, num_heads, tokens), axis=-1)
        o = jnp.einsum("bqm,bmc->bqc", w.reshape(batch, tokens, num_heads * tokens), blocks(v))
        return output(p, o.reshape(batch, tokens, num_heads, head))

    def broadcast_sum(p, x):  # no products at all: multiply-and-reduce over the head width
        q, k, v = project(p, x, "query") / np.sqrt(head), project(p, x, "key"), project(p, x, "value")
        w = jax.nn.softmax(jnp.sum(q[:, :, None] * k[:, None], axis=-1), axis=2)  # [B, q, k, H]
        return output(p, jnp.sum(w[..., None] * v[:, None], axis=2))

    reference = layer.apply(params, x)
    variants = {
        "flax MultiHeadAttention": layer.apply,
        "einsum, heads as a batch dimension": einsum_heads,
        "block-diagonal keys: one product for all heads": block_diagonal,
        "broadcast multiply and sum (no matrix products)": broadcast_sum,
    }
    times = {}
    for name, fn in variants.items():
        np.testing.assert_allclose(np.asarray(fn(params, x)), np.asarray(reference), rtol=1e-4, atol=1e-5)
        grad = jit(jax.grad(lambda p, x, fn=fn: jnp.sum(jnp.sin(fn(p, x))), argnums=(0, 1)))
        times[name] = timed(grad, (params, x), repeats)
    return times


def by_operation(fn, args, repeats: int) -> dict[str, tuple[int, float]]:
    """XLA:CPU's own timings of `fn`'s operations (a jax.profiler trace of `repeats` calls),
    summed by kind (the name up to its number: `ynn_fusion`, `dot`, ...) -> {kind: (count, ms)}
    per call."""
    import collections
    import gzip
    import json
    import re
    import tempfile

    import jax

    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        for _ in range(repeats):
            jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        [trace] = Path(folder).rglob("*.trace.json.gz")
        events = json.loads(gzip.decompress(trace.read_bytes()))["traceEvents"]
    names = set(re.findall(r"%([\w.\-]+) = ", fn.lower(*args).compile().as_text()))  # the program's operations
    kinds: dict[str, list] = collections.defaultdict(lambda: [0, 0.0])
    for event in events:
        if event.get("ph") == "X" and event["name"] in names and not event["name"].startswith(("while", "call")):
            kind = kinds[re.sub(r"\.\d+$", "", event["name"])]
            kind[0] += 1
            kind[1] += event.get("dur", 0) / 1000
    return {name: (count // repeats, ms / repeats) for name, (count, ms) in kinds.items()}


def arithmetic_bound(
    a2c_cost: tuple[float, float], step_cost: tuple[float, float], predictor_updates: int, plain_ms: float
) -> list[str]:
    """What the fit's arithmetic alone allows, from (FLOPs, ms) of A2C's gradient and of one predictor
    step: the fit's FLOPs run at the A2C gradient's rate (large products, the best this CPU does
    here), added to a plain A2C update, penalty not counted."""
    (a2c_flops, a2c_ms), (step_flops, step_ms) = a2c_cost, step_cost
    fit_flops = predictor_updates * step_flops
    fit_ms_at_a2c_rate = fit_flops / (a2c_flops / a2c_ms)
    return [
        f"The fit's {predictor_updates} steps are {fit_flops / 1e6:,.0f} MFLOP, "
        f"{fit_flops / a2c_flops:.2f}x the A2C gradient's. Were they run at the A2C gradient's rate, they "
        f"would take {fit_ms_at_a2c_rate:.1f} ms, and EvA-RL / plain A2C could reach at most "
        f"{plain_ms / (plain_ms + fit_ms_at_a2c_rate):.2f} before the penalty is counted; at the predictor's own "
        f"rate ({step_flops / step_ms / 1e6:.1f} GFLOP/s: products of 16 features, 4 per head) the fit takes "
        f"{predictor_updates * step_ms:.1f} ms and the bound is {plain_ms / (plain_ms + predictor_updates * step_ms):.2f}.",
    ]


def main() -> None:
    import jax
    import optax

    from evagate.api import suite_context
    from evagate.train.co_learning import finished_episodes, fit_predictor, psi_and_grad, store_finished
    from evagate.train.config import TrainConfig
    from evagate.train.eva_a2c import (
        batch_advantages,
        init_state,
        policy_objective,
        update_compiler_options,
        update_step,
    )
    from evagate.train.parts import make_parts
    from evagate.train.penalty import penalty_inputs
    from evagate.train.rollouts import assessment_returns, assessment_rollouts, collect_batch
    from evagate.train.state import fit_pool

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="gymnax:Breakout-MinAtar", choices=sorted(SUITES))
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--xla-defaults", action="store_true", help="compile at XLA's defaults, not training's options")
    args = parser.parse_args()
    ctx = suite_context(ROOT / "suites" / SUITES[args.env])
    config = TrainConfig(beta=0.01, warmup_samples=0)
    if not args.xla_defaults:
        COMPILER_OPTIONS.update(update_compiler_options(config, jax.default_backend()))
    parts = make_parts(config, ctx.deployment, ctx.assessment, ctx.start_states)
    update = jit(lambda s: update_step(parts, s))
    state = init_state(parts, jax.random.PRNGKey(0))
    for _ in range(40):
        state = update(state)[0]
    state = jax.block_until_ready(state)
    key = jax.random.PRNGKey(1)
    a, s, p, d = jax.random.split(key, 4)
    params = state.policy_params

    xi = jit(lambda st, k: assessment_returns(assessment_rollouts(parts, st.policy_params, k), config.assessment_gamma))
    xi_returns = xi(state, a)
    rollouts = jit(lambda st, k: assessment_rollouts(parts, st.policy_params, k))
    score_rollouts = rollouts(state, s)
    collect = jit(lambda st, x, k: collect_batch(parts, st, x, k))
    carry, batch = collect(state, xi_returns, key)
    advantages_fn = jit(lambda b, c: batch_advantages(config, b, parts.policy.value(params, c.obs)))
    advantages, targets = advantages_fn(batch, carry)

    def bookkeeping(st, b):
        finished = finished_episodes(b, st.episodes, config.episodes_per_policy)
        return store_finished(config, st.buffer, st.calibration, finished, st.update)

    book = jit(bookkeeping)
    buffer, _ = book(state, batch)
    fit = jit(
        lambda st, buf, k: fit_predictor(
            parts, st.predictor_params, st.predictor_opt, fit_pool(buf, st.population), k, True
        )
    )

    def penalty(st, b, x, k):
        return penalty_inputs(
            lambda obs: parts.policy.value(params, obs),
            lambda obs: psi_and_grad(parts, st.predictor_params, x, obs),
            b,
            st.episodes,
            k,
            config.penalty_starts,
            config.gamma,
        )

    penalty_fn = jit(penalty)
    inputs = penalty_fn(state, batch, xi_returns, d)

    def grads(st, b, adv, tgt, pen, score):
        return jax.value_and_grad(
            lambda q: policy_objective(parts, q, b, adv, tgt, pen, score, config.beta, True), has_aux=True
        )(st.policy_params)

    grads_fn = jit(grads)
    a2c_grads_fn = jit(lambda st, b, adv, tgt: grads(st, b, adv, tgt, None, None))
    (_, _), gradient = grads_fn(state, batch, advantages, targets, inputs, score_rollouts)

    def apply(st, g):
        updates, opt = parts.policy_tx.update(g, st.policy_opt, st.policy_params)
        return optax.apply_updates(st.policy_params, updates), opt

    apply_fn = jit(apply)

    parts_ms = {
        "assessment rollouts, set 1 (Xi_A: k states x M rollouts x H_A steps)": timed(xi, (state, a), args.repeats),
        "assessment rollouts, set 2 (the penalty's scores)": timed(rollouts, (state, s), args.repeats),
        "A2C batch: 64 envs x 100 steps (policy forward, env step, episode bookkeeping)": timed(
            collect, (state, xi_returns, key), args.repeats
        ),
        "advantages (GAE) and the critic's bootstrap value": timed(advantages_fn, (batch, carry), args.repeats),
        "finished episodes and buffer writes": timed(book, (state, batch), args.repeats),
        f"predictor fit: {config.predictor_updates} steps (gathers, forward, backward, Adam)": timed(
            fit, (state, buffer, p), args.repeats
        ),
        "penalty inputs: psi and dpsi/dg at 64 starts, the critic's V": timed(
            penalty_fn, (state, batch, xi_returns, d), args.repeats
        ),
        "policy gradient with the penalty (A2C loss + Eq. 7 terms, chain term)": timed(
            grads_fn, (state, batch, advantages, targets, inputs, score_rollouts), args.repeats
        ),
        "policy gradient, A2C loss alone": timed(a2c_grads_fn, (state, batch, advantages, targets), args.repeats),
        "optimizer (clip, Adam) and the parameter update": timed(apply_fn, (state, gradient), args.repeats),
    }
    # as training runs it: the state donated (a copy: the parts above keep `state`)
    donated = jax.jit(lambda st: update_step(parts, st), compiler_options=COMPILER_OPTIONS, donate_argnums=0)
    whole = timed_updates(donated, jax.tree_util.tree_map(lambda x: x.copy(), state), args.repeats)
    plain_ms = plain_a2c_update_ms(ctx, args.repeats)
    step_fn, step_args = predictor_step_fn(parts, config)
    predictor_ms = predictor_step_parts(parts, config, args.repeats)
    a2c_cost = (flops(a2c_grads_fn, (state, batch, advantages, targets)), parts_ms["policy gradient, A2C loss alone"])
    step_cost = (flops(step_fn, step_args), predictor_ms["forward and backward (value_and_grad)"])
    arithmetic = {
        "policy gradient, A2C loss alone (64 x 100 samples)": a2c_cost,
        f"one predictor step's forward and backward (batch {config.predictor_batch})": step_cost,
    }
    tokens = 2 * parts.start_obs.shape[0] + 1
    variants_ms = attention_variants(
        config.predictor_heads, config.predictor_hidden, config.predictor_batch, tokens, args.repeats
    )
    operations = by_operation(step_fn, step_args, args.repeats)
    op_total = sum(ms for _, ms in operations.values())
    for name, ms in parts_ms.items():
        print(f"{ms:8.2f} ms  {name}", flush=True)
    print(f"{whole:8.2f} ms  the whole update (jitted as training runs it)")
    summed = sum(ms for name, ms in parts_ms.items() if name != "policy gradient, A2C loss alone")
    steps = config.num_envs * config.num_steps
    lines = [
        f"# Where an EvA-RL update's time goes: {args.env}",
        "",
        f"Command: `python benchmarks/eva_profile.py --env {args.env} --repeats {args.repeats}"
        f"{' --xla-defaults' if args.xla_defaults else ''}` (2-core CPU, nothing else running).",
        "",
        "Compiled with XLA's default options."
        if not COMPILER_OPTIONS
        else f"Every part compiled with the XLA options `evagate train` gives the update: `{COMPILER_OPTIONS}`.",
        "",
        "Paper settings (64 envs x 100 steps, beta 0.01, the co-learned appendix-B predictor, "
        f"{config.predictor_updates} predictor updates of batch {config.predictor_batch} per policy update, "
        f"{config.penalty_starts} penalty starts, k = {parts.start_obs.shape[0]} start states); the state warmed "
        "by 40 updates. Each part jitted alone and timed on the same state (median of the repeats); alone, a "
        "part loses the fusion XLA finds in the whole update, so the parts need not sum to it.",
        "",
        "| part | ms | share of the parts |",
        "| --- | ---: | ---: |",
        *[
            f"| {name} | {ms:.2f} | {'-' if name == 'policy gradient, A2C loss alone' else f'{ms / summed:.0%}'} |"
            for name, ms in parts_ms.items()
        ],
        f"| **sum of the parts (the A2C-alone gradient left out)** | {summed:.2f} | 100% |",
        f"| **the whole update, jitted as training runs it** | {whole:.2f} | |",
        "",
        f"The whole update is {steps} environment steps: {steps / whole * 1000:,.0f} env-steps/s. A plain A2C"
        f" update (no assessment, pairs, buffer or predictor), timed in the same process: {plain_ms:.2f} ms"
        f" ({steps / plain_ms * 1000:,.0f} env-steps/s); EvA-RL / plain A2C = {plain_ms / whole:.2f}.",
        "",
        "## Arithmetic: what the paper's predictor fit costs against A2C's gradient",
        "",
        "Floating-point operations from XLA's cost analysis of each jitted function (loop-free), and the rate"
        " each runs at here.",
        "",
        "| computation | MFLOP | ms | GFLOP/s |",
        "| --- | ---: | ---: | ---: |",
        *[f"| {name} | {f / 1e6:,.0f} | {ms:.2f} | {f / ms / 1e6:.1f} |" for name, (f, ms) in arithmetic.items()],
        "",
        *arithmetic_bound(a2c_cost, step_cost, config.predictor_updates, plain_ms),
        "",
        f"## Inside one predictor step (batch {config.predictor_batch}, {2 * parts.start_obs.shape[0] + 1} tokens, "
        "hidden 16, 4 heads, 4 layers)",
        "",
        "| part | ms |",
        "| --- | ---: |",
        *[f"| {name} | {ms:.2f} |" for name, ms in predictor_ms.items()],
        "",
        "### The same step's forward and backward, by XLA operation",
        "",
        f"From a `jax.profiler` trace of {args.repeats} calls: XLA:CPU's own time for each kind of operation"
        f" (per call; {op_total:.1f} ms in all). `dot` is a matrix product (the per-head products among them),"
        " `ynn_fusion` (at XLA's defaults) a fused group of small operations run by the YNNPACK library,"
        " `*_fusion` XLA's own loops (copies, transposes, elementwise work), `wrapped_*` a lone reduction.",
        "",
        "| operation | count | ms | share |",
        "| --- | ---: | ---: | ---: |",
        *[
            f"| {name} | {count} | {ms:.2f} | {ms / op_total:.0%} |"
            for name, (count, ms) in sorted(operations.items(), key=lambda kv: -kv[1][1])[:10]
        ],
        "",
        f"### One attention layer's gradient, four ways (batch {config.predictor_batch}, {tokens} tokens)",
        "",
        "Each on flax's parameters and checked against flax's output.",
        "",
        "| formulation | ms |",
        "| --- | ---: |",
        *[f"| {name} | {ms:.2f} |" for name, ms in variants_ms.items()],
        "",
    ]
    path = RESULTS / "eva-profile.md"
    write_text(path, "\n".join(lines))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
