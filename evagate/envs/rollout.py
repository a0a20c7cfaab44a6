"""Assessment and deployment rollouts: jitted, fixed horizon, alive-masked (`evagate.envs.unroll`).

Rewards after the first `terminated | truncated` are masked out, and adapters never reset by
themselves, so a fixed-horizon assessment can never be contaminated by a new episode.
Compiled functions are cached per (env, policy, horizon, gamma, count): adapters and policy
kinds are frozen, hashable dataclasses.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from evagate.envs.base import EnvAdapter
from evagate.envs.unroll import discounted_sum, unroll_batch
from evagate.nets.kinds import defined_action
from evagate.nets.policy import Policy


def discounted_returns(
    env: EnvAdapter,
    policy: Policy,
    policy_params: Any,
    env_params: Any,
    obs: jax.Array,
    state: Any,
    keys: jax.Array,
    horizon: int,
    gamma: float,
) -> jax.Array:
    """g(h) = sum_{t<H} gamma^t r_t of B rollouts side by side, from `obs [B, ...]` and `state [B, ...]`
    with `keys [B]`, each masked after its first done. -> [B]

    A rollout in which the policy acted on an undefined distribution (`defined_action`) has no
    return: it is NaN, which every caller refuses, rather than the return of actions the policy
    never chose."""
    act = lambda o, act_key: defined_action(policy, policy_params, o, act_key)
    rewards, alive, defined = unroll_batch(
        env, env_params, act, obs, state, keys, horizon, lambda s: (s.reward, s.alive, s.info)
    )
    returns = jax.vmap(lambda r, a: discounted_sum(r, a, gamma))(rewards, alive)
    undefined = jnp.any(alive & ~defined, axis=1)
    return jnp.where(undefined, jnp.nan, returns)


def _repeated(tree: Any, repeats: int) -> Any:
    """Each leaf's rows repeated `repeats` times in place: `[n, ...]` -> `[n * repeats, ...]`."""
    return jax.tree_util.tree_map(lambda leaf: jnp.repeat(leaf, repeats, axis=0), tree)


def _flat(keys: jax.Array) -> jax.Array:
    """Keys `[n, m]` (of raw or typed keys) -> `[n * m]`, row by row."""
    return keys.reshape((keys.shape[0] * keys.shape[1], *keys.shape[2:]))


@functools.cache
def assessment_fn(env: EnvAdapter, policy: Policy, horizon: int, gamma: float, rollouts: int) -> Callable:
    """Jitted `(policy_params, env_params, stored_states [k, ...], key) -> (start_obs [k, obs], returns [k, M])`.

    Rollout j from stored state i uses key `jax.random.split(key, (k, M))[i, j]`."""

    def run(policy_params, env_params, stored_states, key):
        num_states = jax.tree_util.tree_leaves(stored_states)[0].shape[0]
        keys = jax.random.split(key, (num_states, rollouts))
        obs, state = jax.vmap(lambda stored: env.reset_to(stored, env_params))(stored_states)
        returns = discounted_returns(
            env, policy, policy_params, env_params, *_repeated((obs, state), rollouts), _flat(keys), horizon, gamma
        )
        return obs, returns.reshape(num_states, rollouts)

    return jax.jit(run)


@functools.cache
def deployment_fn(env: EnvAdapter, policy: Policy, horizon: int, gamma: float, episodes: int) -> Callable:
    """Jitted `(policy_params, env_params, key) -> (query_obs [N, obs], returns [N])`, s_D ~ mu_D."""

    def run(policy_params, env_params, key):
        reset_key, rollout_key = jax.random.split(key)
        obs, states = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(reset_key, episodes))
        returns = discounted_returns(
            env, policy, policy_params, env_params, obs, states, jax.random.split(rollout_key, episodes), horizon, gamma
        )
        return obs, returns

    return jax.jit(run)


@functools.cache
def query_states_fn(env: EnvAdapter, count: int) -> Callable:
    """Jitted `(env_params, key) -> query_obs [N, obs]`: s_D ~ mu_D, no rollout."""
    return jax.jit(
        lambda env_params, key: jax.vmap(lambda k: env.reset(k, env_params)[0])(jax.random.split(key, count))
    )


@functools.cache
def deployment_repeats_fn(
    env: EnvAdapter, policy: Policy, horizon: int, gamma: float, states: int, repeats: int
) -> Callable:
    """Jitted `(policy_params, env_params, key) -> (query_obs [S, obs], returns [S, R])`: S start
    states s_D ~ mu_D, each rolled out R times. R >= 2 lets calibration subtract the return
    variance from a squared error (`evagate.gate.certify`)."""

    def run(policy_params, env_params, key):
        reset_key, rollout_key = jax.random.split(key)
        obs, env_states = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(reset_key, states))
        # Repeat r of state i uses split(split(rollout_key, S)[i], R)[r].
        keys = jax.vmap(lambda state_key: jax.random.split(state_key, repeats))(jax.random.split(rollout_key, states))
        returns = discounted_returns(
            env, policy, policy_params, env_params, *_repeated((obs, env_states), repeats), _flat(keys), horizon, gamma
        )
        return obs, returns.reshape(states, repeats)

    return jax.jit(run)
