"""Logging behaviour data: episodes of a behaviour policy in the deployment environment.

The behaviour is the bundle's policy mixed with uniform actions, pi_b = (1 - eps) pi + eps / A:
eps > 0 gives every action support, which importance sampling needs when the evaluated policy is
another one (section 2's coverage assumption). For continuous actions the mixture is with the
uniform density on the control range [-1, 1]^A, pi_b = (1 - eps) pi + eps 2^-A on the box, and the
data record log pi_b: an 8-dimensional Gaussian's density under- or overflows a float.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.envs.base import EnvAdapter
from evagate.envs.unroll import Step, unroll_batch
from evagate.nets.policy import Policy, shared_kernel_form
from evagate.ope.data import LoggedData


def mixed_with_uniform_probs(probs: jax.Array, epsilon: float) -> jax.Array:
    """(1 - epsilon) pi(.|s) + epsilon / A: `probs [..., A]` -> `[..., A]`. 0 <= epsilon <= 1."""
    return (1.0 - epsilon) * probs + epsilon / probs.shape[-1]


def mixed_with_uniform_log_density(log_policy: jax.Array, action: jax.Array, epsilon: float) -> jax.Array:
    """log[(1 - epsilon) pi(a) + epsilon U(a)], U uniform on the control box [-1, 1]^A:
    `log_policy []` = log pi(a), `action [A]` -> []. 0 < epsilon <= 1."""
    assert action.ndim == 1 and jnp.ndim(log_policy) == 0, (action.shape, jnp.shape(log_policy))
    inside = jnp.all(jnp.abs(action) <= 1.0)
    log_uniform = jnp.where(inside, -action.shape[0] * jnp.log(2.0), -jnp.inf)
    return jnp.logaddexp(jnp.log1p(-epsilon) + log_policy, jnp.log(epsilon) + log_uniform)


@functools.cache
def logged_episodes_fn(env: EnvAdapter, policy: Policy, horizon: int, episodes: int, epsilon: float) -> Callable:
    """Jitted `(policy_params, env_params, key) -> dict of [N, T] arrays` from s_0 ~ mu_D."""
    continuous = env.action_space.kind == "continuous"

    def behaviour_action(policy_params, obs, key):
        """(a ~ pi_b, pi_b(a) for discrete or log pi_b(a) for continuous actions)."""
        if not continuous:
            probs = mixed_with_uniform_probs(policy.action_probs(policy_params, obs), epsilon)
            action = jax.random.categorical(key, jnp.log(probs))
            return action, probs[action]
        (dim,) = env.action_space.shape
        policy_key, uniform_key, choice_key = jax.random.split(key, 3)
        uniform = jax.random.uniform(uniform_key, (dim,), minval=-1.0, maxval=1.0)
        action = jnp.where(
            jax.random.uniform(choice_key) < epsilon, uniform, policy.action(policy_params, obs, policy_key)
        )
        log_policy = policy.log_prob(policy_params, obs, action)
        if epsilon == 0.0:
            return action, log_policy
        return action, mixed_with_uniform_log_density(log_policy, action, epsilon)

    def logged(step: Step) -> tuple:
        """A step as the log keeps it: zeros (probability 1) once the episode has ended."""
        alive = step.alive
        return (
            jnp.where(alive, step.obs, jnp.zeros_like(step.obs)),
            jnp.where(alive, step.action, jnp.zeros_like(step.action)),
            jnp.where(alive, step.reward, 0.0),
            jnp.where(alive, step.info, 0.0 if continuous else 1.0),
            alive,
        )

    def episodes_of(policy_params, env_params, key):
        # Episode i resets with split(key_i)[0] and rolls out with split(key_i)[1], key_i = split(key, N)[i].
        reset_keys, rollout_keys = jax.vmap(jax.random.split, out_axes=1)(jax.random.split(key, episodes))
        obs, state = jax.vmap(lambda k: env.reset(k, env_params))(reset_keys)
        act = lambda o, act_key: behaviour_action(policy_params, o, act_key)
        obs, actions, rewards, probs, alive = unroll_batch(
            env, env_params, act, obs, state, rollout_keys, horizon, logged
        )
        return {"obs": obs, "actions": actions, "rewards": rewards, "behaviour": probs, "lengths": alive.sum(axis=1)}

    return jax.jit(episodes_of)


def log_behaviour(
    env: EnvAdapter,
    policy: Policy,
    policy_params: Any,
    key: jax.Array,
    episodes: int,
    horizon: int,
    epsilon: float = 0.0,
) -> LoggedData:
    """`episodes` trajectories of at most `horizon` steps of pi_b from the deployment start states."""
    env_params = env.with_time_limit(env.default_params(), horizon)
    kernel_policy, kernel_params = shared_kernel_form(policy, policy_params)
    out = jax.device_get(
        logged_episodes_fn(env, kernel_policy, horizon, episodes, float(epsilon))(kernel_params, env_params, key)
    )
    behaviour = np.asarray(out["behaviour"], np.float32)
    continuous = env.action_space.kind == "continuous"
    return LoggedData(
        obs=np.asarray(out["obs"]),
        actions=np.asarray(out["actions"], np.float32 if continuous else np.int32),
        rewards=np.asarray(out["rewards"], np.float32),
        behaviour_probs=None if continuous else behaviour,
        lengths=np.asarray(out["lengths"], np.int32),
        env=env.env_id,
        horizon=horizon,
        behaviour_log_probs=behaviour if continuous else None,
    )
