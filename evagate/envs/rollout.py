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

from evagate.envs.base import EnvAdapter
from evagate.envs.unroll import discounted_sum, unroll
from evagate.nets.policy import Policy


def discounted_return(
    env: EnvAdapter,
    policy: Policy,
    policy_params: Any,
    env_params: Any,
    obs: jax.Array,
    state: Any,
    key: jax.Array,
    horizon: int,
    gamma: float,
) -> jax.Array:
    """g(h) = sum_{t<H} gamma^t r_t of one rollout from (obs, state), masked after the first done. -> []"""
    act = lambda o, act_key: (policy.action(policy_params, o, act_key), None)
    rewards, alive = unroll(env, env_params, act, obs, state, key, horizon, lambda step: (step.reward, step.alive))
    return discounted_sum(rewards, alive, gamma)


@functools.cache
def assessment_fn(env: EnvAdapter, policy: Policy, horizon: int, gamma: float, rollouts: int) -> Callable:
    """Jitted `(policy_params, env_params, stored_states [k, ...], key) -> (start_obs [k, obs], returns [k, M])`."""

    def run(policy_params, env_params, stored_states, key):
        num_states = jax.tree_util.tree_leaves(stored_states)[0].shape[0]
        keys = jax.random.split(key, (num_states, rollouts))

        def from_state(stored, state_keys):
            obs, state = env.reset_to(stored, env_params)
            returns = jax.vmap(
                lambda k: discounted_return(env, policy, policy_params, env_params, obs, state, k, horizon, gamma)
            )(state_keys)
            return obs, returns

        return jax.vmap(from_state)(stored_states, keys)

    return jax.jit(run)


@functools.cache
def deployment_fn(env: EnvAdapter, policy: Policy, horizon: int, gamma: float, episodes: int) -> Callable:
    """Jitted `(policy_params, env_params, key) -> (query_obs [N, obs], returns [N])`, s_D ~ mu_D."""

    def run(policy_params, env_params, key):
        reset_key, rollout_key = jax.random.split(key)
        obs, states = jax.vmap(lambda k: env.reset(k, env_params))(jax.random.split(reset_key, episodes))
        returns = jax.vmap(
            lambda o, s, k: discounted_return(env, policy, policy_params, env_params, o, s, k, horizon, gamma)
        )(obs, states, jax.random.split(rollout_key, episodes))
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

        def from_state(o, s, state_key):
            return jax.vmap(
                lambda k: discounted_return(env, policy, policy_params, env_params, o, s, k, horizon, gamma)
            )(jax.random.split(state_key, repeats))

        returns = jax.vmap(from_state)(obs, env_states, jax.random.split(rollout_key, states))
        return obs, returns

    return jax.jit(run)
