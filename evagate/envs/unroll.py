"""One policy-in-environment unroll (Brax's `generate_unroll` is the model): a fixed number of
steps from a given state, alive-masked after the first `terminated | truncated`. Assessment and
deployment returns (the gate's and training's), start-state sampling and OPE logging are each this
unroll and a `record` of what they keep per step; training's A2C batch, which resets finished
episodes, steps through `evagate.envs.wrappers.auto_reset_step` instead.

Adapters never reset by themselves, so the steps after an episode ended still run, on a state
that no longer changes the record: every consumer masks them with `alive`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from evagate.envs.base import EnvAdapter

# (obs, key) -> (action, info): what the acting policy chose, and anything it reports beside it
# (a behaviour policy's probability of its action, for OPE).
Act = Callable[[jax.Array, jax.Array], tuple[jax.Array, Any]]


class Step(NamedTuple):
    """One step t of an unroll: what the policy saw and did, and what came of it."""

    obs: jax.Array  # o_t
    state: Any  # s_t, the environment state the action was taken in
    action: jax.Array
    info: Any  # the second result of `act`
    reward: jax.Array  # r_t
    alive: jax.Array  # bool: no episode end before step t


def unroll(
    env: EnvAdapter,
    env_params: Any,
    act: Act,
    obs: jax.Array,
    state: Any,
    key: jax.Array,
    horizon: int,
    record: Callable[[Step], Any],
) -> Any:
    """`horizon` steps of `act` from (obs, state) -> `record(step)` of each, stacked `[horizon, ...]`.

    Each step's key is split into the action's key and the environment's, in that order, and the
    step keys are `jax.random.split(key, horizon)`. One episode of `unroll_batch`."""
    obs, state, key = jax.tree_util.tree_map(lambda leaf: jnp.expand_dims(leaf, 0), (obs, state, key))
    recorded = unroll_batch(env, env_params, act, obs, state, key, horizon, record)
    return jax.tree_util.tree_map(lambda leaf: leaf[0], recorded)


def unroll_batch(
    env: EnvAdapter,
    env_params: Any,
    act: Act,
    obs: jax.Array,
    state: Any,
    keys: jax.Array,
    horizon: int,
    record: Callable[[Step], Any],
) -> Any:
    """`unroll` of B episodes side by side: `obs`, `state` and `keys` lead with `[B]`; -> `record`
    of each step of each episode, stacked `[B, horizon, ...]`. Episode b is `unroll` from `keys[b]`.

    The step (`act`, `env.step`, `record`) is vmapped inside one scan, as Brax's `generate_unroll`
    steps a batched environment, rather than the scan being vmapped: JAX batches a vmapped scan's
    body again until its carry's batching settles, once per vmap level, and for a Brax environment
    that retracing was most of the time to build a rollout kernel."""
    num_episodes = jax.tree_util.tree_leaves(obs)[0].shape[0]
    step_keys = jax.vmap(lambda key: jax.random.split(key, horizon))(keys)  # [B, H]
    assert step_keys.shape[:2] == (num_episodes, horizon), step_keys.shape

    def one_step(obs, state, alive, step_key):
        act_key, env_key = jax.random.split(step_key)
        action, info = act(obs, act_key)
        out = env.step(env_key, state, action, env_params)
        kept = record(Step(obs, state, action, info, out.reward, alive))
        done = jnp.logical_or(out.terminated, out.truncated)
        return (out.obs, out.state, alive & ~done), kept

    def body(carry, keys_t):
        return jax.vmap(one_step)(*carry, keys_t)

    alive = jnp.ones(num_episodes, dtype=bool)
    _, kept = jax.lax.scan(body, (obs, state, alive), jnp.swapaxes(step_keys, 0, 1))
    return jax.tree_util.tree_map(lambda leaf: jnp.swapaxes(leaf, 0, 1), kept)


def discounted_sum(rewards: jax.Array, alive: jax.Array, gamma: float) -> jax.Array:
    """g = sum_t gamma^t r_t over the alive steps of `rewards` `[H]`, accumulated in step order
    with a running discount, as a return is summed while it is earned. -> []"""
    assert rewards.ndim == 1 and alive.shape == rewards.shape, (rewards.shape, alive.shape)

    def body(carry, step):
        total, discount = carry
        reward, live = step
        # A step after the episode's end adds nothing, even a NaN reward (0 * NaN is NaN); the
        # product keeps its form so that live steps round as they always have.
        return (total + live * discount * jnp.where(live > 0, reward, 0.0), discount * gamma), None

    init = (jnp.float32(0.0), jnp.float32(1.0))
    (total, _), _ = jax.lax.scan(body, init, (rewards, alive.astype(jnp.float32)))
    return total
