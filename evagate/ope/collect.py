"""Logging behaviour data: episodes of a behaviour policy in the deployment environment.

The behaviour is the bundle's policy mixed with uniform actions, pi_b = (1 - eps) pi + eps / A:
eps > 0 gives every action support, which importance sampling needs when the evaluated policy is
another one (section 2's coverage assumption).
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from evagate.envs.base import EnvAdapter
from evagate.ope.data import LoggedData
from evagate.policy import Policy


@functools.lru_cache(maxsize=None)
def logged_episodes_fn(env: EnvAdapter, policy: Policy, horizon: int, episodes: int, epsilon: float) -> Callable:
    """Jitted `(policy_params, env_params, key) -> dict of [N, T] arrays` from s_0 ~ mu_D."""
    num_actions = env.action_space.n

    def episode(policy_params, env_params, key):
        reset_key, rollout_key = jax.random.split(key)
        obs, state = env.reset(reset_key, env_params)

        def step(carry, step_key):
            obs, state, alive = carry
            act_key, env_key = jax.random.split(step_key)
            probs = (1.0 - epsilon) * policy.action_probs(policy_params, obs) + epsilon / num_actions
            action = jax.random.categorical(act_key, jnp.log(probs))
            out = env.step(env_key, state, action, env_params)
            record = (jnp.where(alive, obs, jnp.zeros_like(obs)), jnp.where(alive, action, 0),
                      jnp.where(alive, out.reward, 0.0), jnp.where(alive, probs[action], 1.0), alive)
            alive = alive & ~jnp.logical_or(out.terminated, out.truncated)
            return (out.obs, out.state, alive), record

        _, (obs, actions, rewards, probs, alive) = jax.lax.scan(
            step, (obs, state, jnp.bool_(True)), jax.random.split(rollout_key, horizon))
        return {"obs": obs, "actions": actions, "rewards": rewards, "behaviour_probs": probs,
                "lengths": alive.sum()}

    return jax.jit(lambda params, env_params, key: jax.vmap(lambda k: episode(params, env_params, k))(
        jax.random.split(key, episodes)))


def log_behaviour(env: EnvAdapter, policy: Policy, policy_params: Any, key: jax.Array, episodes: int,
                  horizon: int, epsilon: float = 0.0) -> LoggedData:
    """`episodes` trajectories of at most `horizon` steps of pi_b from the deployment start states."""
    env_params = env.with_time_limit(env.default_params(), horizon)
    out = jax.device_get(logged_episodes_fn(env, policy, horizon, episodes, float(epsilon))(policy_params, env_params, key))
    return LoggedData(obs=np.asarray(out["obs"]), actions=np.asarray(out["actions"], np.int32),
                      rewards=np.asarray(out["rewards"], np.float32),
                      behaviour_probs=np.asarray(out["behaviour_probs"], np.float32),
                      lengths=np.asarray(out["lengths"], np.int32), env=env.env_id, horizon=horizon)
