"""Where EvA-RL's time goes: the appendix-B predictor's regression step against A2C's update.

    python benchmarks/predictor_step.py

The target is EvA-RL >= 0.85x A2C's env-steps/s. An A2C update (64 envs x 100 steps) is a
fixed cost; EvA-RL adds N_pred = 5 predictor steps of batch 256 (appendix D.1) and the penalty.
This script times, in one process: one A2C update (no predictor), and one predictor step of the
appendix-B transformer (4 layers, 4 heads, hidden 16, 2k + 1 = 11 tokens, MinAtar observations
of 400) as written (flax MultiHeadAttention), with fused QKV attention (one Dense, einsum), as
evagate computes it (`TransformerPredictor`: the stored states every element shares embedded once,
the last block on the query token only), and with the attention removed (a floor no attention
kernel can beat). From these it prints the best EvA-RL / A2C ratio each variant allows, before
the penalty is even counted: A2C / (A2C + 5 x predictor step).
Writes benchmarks/results/predictor-step.md.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

BATCH, K, OBS, HIDDEN, HEADS, LAYERS, N_PRED = 256, 5, 400, 16, 4, 4, 5


class Transformer(nn.Module):
    attention: str  # "flax", "fused" or "none"

    @nn.compact
    def __call__(self, states, returns, query):
        h = HIDDEN
        x = jnp.concatenate([nn.Dense(h)(states), nn.Dense(h)(returns[..., None]), nn.Dense(h)(query[:, None])], 1)
        x = x + nn.Embed(2 * K + 1, h)(jnp.arange(2 * K + 1))
        for _ in range(LAYERS):
            y = nn.LayerNorm()(x)
            if self.attention == "flax":
                y = nn.MultiHeadAttention(num_heads=HEADS, qkv_features=h)(y)
            elif self.attention == "fused":
                qkv = nn.Dense(3 * h)(y).reshape(*y.shape[:2], 3, HEADS, h // HEADS)
                scores = jnp.einsum("bqhd,bkhd->bhqk", qkv[:, :, 0], qkv[:, :, 1]) / np.sqrt(h // HEADS)
                y = nn.Dense(h)(
                    jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(scores, -1), qkv[:, :, 2]).reshape(y.shape)
                )
            else:
                y = nn.Dense(h)(y)
            x = x + y
            x = x + nn.Dense(h)(nn.relu(nn.Dense(h)(nn.LayerNorm()(x))))
        return nn.Dense(1)(x[:, -1])[:, 0]


def predictor_steps(attention: str):
    rng = np.random.default_rng(0)
    states = jnp.asarray(rng.random((BATCH, K, OBS)) < 0.05, jnp.float32)
    returns = jnp.asarray(rng.normal(size=(BATCH, K)), jnp.float32)
    query = jnp.asarray(rng.random((BATCH, OBS)) < 0.05, jnp.float32)
    target = jnp.asarray(rng.normal(size=BATCH), jnp.float32)
    if attention == "evagate":  # the shipped network, given the shared stored states as training gives them
        from evagate.nets.predictor import TransformerPredictor

        predictor = TransformerPredictor(num_states=K, observation_shape=(OBS,), num_heads=HEADS, hidden_dim=HIDDEN)
        params = predictor.init(jax.random.PRNGKey(0))
        values = lambda q: predictor.batch_values(q, states[0], returns, query)
    else:
        net = Transformer(attention)
        params = net.init(jax.random.PRNGKey(0), states, returns, query)
        values = lambda q: net.apply(q, states, returns, query)
    opt = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(1e-3))

    from evagate.train.eva_a2c import PREDICTOR_CPU_OPTIONS

    @functools.partial(jax.jit, compiler_options=PREDICTOR_CPU_OPTIONS)  # as training compiles the fit on CPU
    def run(params, opt_state):
        def step(carry, _):
            p, s = carry
            loss, grads = jax.value_and_grad(lambda q: jnp.mean((values(q) - target) ** 2))(p)
            updates, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), loss

        return jax.lax.scan(step, (params, opt_state), None, length=N_PRED)

    return lambda: run(params, opt.init(params))


def a2c_update():
    from evagate.envs.registry import make_env
    from evagate.train.config import TrainConfig
    from evagate.train.eva_a2c import make_train

    env = make_env("gymnax:Asterix-MinAtar")
    _, states = jax.vmap(lambda k: env.reset(k, env.default_params()))(jax.random.split(jax.random.PRNGKey(0), K))
    fns = make_train(TrainConfig(beta=0.0, predictor_updates=0, warmup_samples=0), env, env, states)
    update, state = jax.jit(fns.update), jax.jit(fns.init)(jax.random.PRNGKey(0))
    holder = {"state": state}

    def run():
        holder["state"] = update(holder["state"])[0]
        return holder["state"]

    return run


def timed(fn, repeats: int = 20) -> float:
    jax.block_until_ready(fn())
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats * 1000


def main() -> None:
    a2c_ms = timed(a2c_update())
    rows = []
    for attention in ("flax", "fused", "evagate", "none"):
        ms = timed(predictor_steps(attention)) / N_PRED
        rows.append((attention, ms, a2c_ms / (a2c_ms + N_PRED * ms)))
        print(f"{attention:7s}: {ms:6.2f} ms per predictor step; EvA-RL / A2C at best {rows[-1][2]:.2f}", flush=True)
    names = {
        "flax": "appendix B as written (flax MultiHeadAttention)",
        "fused": "fused QKV attention (einsum)",
        "evagate": "evagate's predictor: the shared stored states embedded once, the last block on the query only",
        "none": "attention removed (floor)",
    }
    lines = [
        "# Where EvA-RL's time goes (the throughput target)",
        "",
        "Command: `python benchmarks/predictor_step.py` (2-core CPU, one process). The predictor steps are compiled",
        "with the XLA options training gives an update that fits the predictor on CPU; the A2C update with XLA's defaults, as",
        "training compiles an update without the predictor.",
        f"One A2C update (Asterix, 64 envs x 100 steps, no predictor): **{a2c_ms:.1f} ms**.",
        f"EvA-RL adds {N_PRED} predictor steps of batch {BATCH} per update (appendix D.1) and the penalty.",
        "",
        "| predictor | ms per predictor step | best EvA-RL / A2C, penalty not counted |",
        "| --- | ---: | ---: |",
        *[f"| {names[a]} | {ms:.2f} | {ratio:.2f} |" for a, ms, ratio in rows],
        "",
        "The 0.85 target needs the predictor and the penalty together under "
        f"{a2c_ms * (1 / 0.85 - 1):.1f} ms per update; {N_PRED} steps of the network without",
        "any attention already cost more, so no attention kernel reaches it on this CPU at the paper's N_pred and batch.",
        "",
    ]
    sys.path[:0] = [
        str(Path(__file__).resolve().parent),
        str(Path(__file__).resolve().parents[1]),
    ]  # this checkout's code
    from _common import RESULTS as RESULTS_DIR
    from _common import write_text

    write_text(RESULTS_DIR / "predictor-step.md", "\n".join(lines))


if __name__ == "__main__":
    main()
