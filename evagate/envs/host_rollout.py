"""Rollouts in host-side (gymnasium) environments: the same quantities as `evagate.envs.rollout`'s
jitted kernels, from a Python loop over a pool of environments.

Only the policy's forward pass is jitted, batched over the pool. Each episode has its own reset
seed and action-key stream, both drawn from the caller's JAX key, so the result does not depend
on the pool size and the same seed gives the same returns. Rewards after the first
`terminated | truncated` are not collected (the environment is not stepped again), matching the
alive mask of the jitted rollouts.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from evagate.envs.base import StoredStateError
from evagate.envs.gymnasium_env import GymnasiumEnv
from evagate.errors import EnvironmentSpecError, InputError, RuntimeFailure
from evagate.nets.kinds import defined_action
from evagate.nets.policy import Policy, shared_kernel_form
from evagate.runtime.progress import advance

POOL_SIZE = 32  # environments stepped together: one batched forward pass per step


class EnvironmentFailure(RuntimeFailure):
    """The user's environment raised during a rollout (exit 3; the caller adds the suite field)."""


@functools.cache
def _batched_action_fn(policy: Policy) -> Callable:
    """Jitted `(params, obs [B, obs], keys [B], t) -> (actions [B, ...], defined [B])`: each
    episode's action at step t is drawn with `fold_in(its key, t)`; `defined` as `defined_action`."""

    def act(params, obs, keys, t):
        return jax.vmap(lambda o, k: defined_action(policy, params, o, jax.random.fold_in(k, t)))(obs, keys)

    return jax.jit(act)


def _guarded(env: GymnasiumEnv, what: str, fn: Callable, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Exception as exc:  # anything the user's environment raises
        message = " ".join(str(exc).split()) or "(no message)"
        raise EnvironmentFailure(f"{env.env_id} raised {type(exc).__name__} in {what}: {message}") from exc


def _observation(env: GymnasiumEnv, what: str, observation: Any) -> np.ndarray:
    """An observation the environment gave, as the policy reads it: of the shape its observation
    space declares, and finite (a wrong one would surface later as the policy's fault)."""
    array = np.asarray(observation, np.float32)
    if array.shape != tuple(env.observation_shape):
        raise EnvironmentFailure(
            f"{env.env_id} gave an observation of shape {list(array.shape)} in {what}; its observation space "
            f"is {list(env.observation_shape)}"
        )
    if not np.all(np.isfinite(array)):
        raise EnvironmentFailure(f"{env.env_id} gave NaN or infinite observations in {what}")
    return array


def _seeds(key: jax.Array, count: int) -> np.ndarray:
    return np.asarray(jax.random.randint(key, (count,), 0, np.iinfo(np.int32).max))


def run_episodes(
    env: GymnasiumEnv,
    policy: Policy,
    policy_params: Any,
    key: jax.Array,
    horizon: int,
    gamma: float,
    starts: list[dict[str, np.ndarray]] | int,
    label: str,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Discounted returns of episodes from `starts` (stored states, one per episode) or from
    `starts` fresh resets (s ~ mu). -> (first observations `[n, obs]`, returns `[n]`, compile_s).
    An episode in which the policy acted on an undefined distribution has a NaN return, as in
    `evagate.envs.rollout.discounted_returns`."""
    n = starts if isinstance(starts, int) else len(starts)
    seed_key, action_key = jax.random.split(key)
    seeds, episode_keys = _seeds(seed_key, n), jax.random.split(action_key, n)
    policy, policy_params = shared_kernel_form(policy, policy_params)
    act = _batched_action_fn(policy)
    pool = [env.make() for _ in range(min(n, POOL_SIZE))]
    hook = None if isinstance(starts, int) else env.require_hook()
    first_obs = np.zeros((n, *env.observation_shape), np.float32)
    returns = np.zeros(n, np.float64)
    undefined = np.zeros(n, bool)
    compile_s = 0.0
    for begin in range(0, n, len(pool)):
        index = np.arange(begin, min(begin + len(pool), n))
        envs = pool[: len(index)]
        reset_obs = []
        for e, i in zip(envs, index, strict=False):
            o, _ = _guarded(env, "reset", e.reset, seed=int(seeds[i]))
            what = "reset"
            if hook is not None:
                assert not isinstance(starts, int)  # a hook is taken only for stored states
                o, what = (
                    _guarded(env, "its state hook's restore", hook.restore, e, starts[i]),
                    "its state hook's restore",
                )
            reset_obs.append(_observation(env, what, o))
        obs = np.stack(reset_obs)
        first_obs[index] = obs
        alive = np.ones(len(index), bool)
        discount = 1.0
        for t in range(horizon):
            if not alive.any():
                break
            started = time.perf_counter()
            actions, defined = jax.device_get(act(policy_params, obs, episode_keys[index], t))
            if begin == 0 and t == 0:
                compile_s = time.perf_counter() - started  # the first call compiles the forward pass
            # An undefined action is never sent: the episode has no return, and the environment is
            # not blamed for what a NaN action would make of it.
            undefined[index] |= alive & ~defined
            alive &= defined
            for j in np.flatnonzero(alive):
                o, reward, terminated, truncated, _ = _guarded(env, "step", envs[j].step, env.action_to_env(actions[j]))
                returns[index[j]] += discount * float(reward)
                obs[j] = _observation(env, "step", o)
                alive[j] = not (terminated or truncated)
            discount *= gamma
            advance(label, begin * horizon + (t + 1) * len(index), n * horizon)
        advance(label, (begin + len(index)) * horizon, n * horizon)
    if not np.all(np.isfinite(returns)):
        raise EnvironmentFailure(f"{env.env_id} gave NaN or infinite rewards")
    returns[undefined] = np.nan
    return first_obs, returns, compile_s


def assessment_returns(
    env: GymnasiumEnv,
    policy: Policy,
    policy_params: Any,
    stored_states: dict[str, np.ndarray],
    key: jax.Array,
    horizon: int,
    gamma: float,
    rollouts: int,
) -> tuple[np.ndarray, np.ndarray, float]:
    """M rollouts from each of k stored states. -> (start obs `[k, obs]`, returns `[k, M]`, compile_s)."""
    k = next(iter(stored_states.values())).shape[0]
    starts = [{name: value[i] for name, value in stored_states.items()} for i in range(k) for _ in range(rollouts)]
    obs, returns, compile_s = run_episodes(
        env, policy, policy_params, key, horizon, gamma, starts, f"assessment rollouts in {env.env_id}"
    )
    return obs[::rollouts], returns.reshape(k, rollouts), compile_s


def deployment_returns(
    env: GymnasiumEnv, policy: Policy, policy_params: Any, key: jax.Array, horizon: int, gamma: float, episodes: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """s_D ~ mu_D (the environment's reset) and their returns. -> (`[N, obs]`, `[N]`, compile_s)."""
    return run_episodes(
        env, policy, policy_params, key, horizon, gamma, episodes, f"deployment rollouts in {env.env_id}"
    )


def query_states(env: GymnasiumEnv, key: jax.Array, count: int) -> np.ndarray:
    """s_D ~ mu_D without a rollout: `[N, obs]` first observations of `count` seeded resets."""
    e = env.make()
    return np.stack(
        [np.asarray(_guarded(env, "reset", e.reset, seed=int(s))[0], np.float32) for s in _seeds(key, count)]
    )


def sample_states(
    env: GymnasiumEnv, policy: Policy, policy_params: Any, key: jax.Array, k: int, episodes: int, steps: int
) -> dict[str, np.ndarray]:
    """k states drawn uniformly among the live steps of `episodes` rollouts (as `evagate.evaluation.sample`
    does for jittable environments), captured with the environment's state hook. -> `[k, ...]`."""
    try:
        hook = env.require_hook()
    except StoredStateError as exc:
        raise EnvironmentSpecError(str(exc), field="--env") from None
    seed_key, action_key, choice_key = jax.random.split(key, 3)
    seeds, episode_keys = _seeds(seed_key, episodes), jax.random.split(action_key, episodes)
    policy, policy_params = shared_kernel_form(policy, policy_params)
    act = _batched_action_fn(policy)
    visited: list[dict[str, np.ndarray]] = []
    e = env.make()
    for i in range(episodes):
        obs, _ = _guarded(env, "reset", e.reset, seed=int(seeds[i]))
        for t in range(steps):
            visited.append(_guarded(env, "its state hook's capture", hook.capture, e))
            action = np.asarray(act(policy_params, np.asarray(obs, np.float32)[None], episode_keys[i][None], t)[0])[0]
            obs, _, terminated, truncated, _ = _guarded(env, "step", e.step, env.action_to_env(action))
            if terminated or truncated:
                break
        advance(f"sampling states in {env.env_id}", i + 1, episodes)
    if len(visited) < k:
        raise InputError(
            f"only {len(visited)} live state{'s were' if len(visited) != 1 else ' was'} visited; ask for fewer than {k} "
            "or more --steps",
            field="--k",
        )
    chosen = np.asarray(jax.random.choice(choice_key, len(visited), (k,), replace=False))
    return {name: np.stack([visited[i][name] for i in chosen]) for name in visited[0]}
