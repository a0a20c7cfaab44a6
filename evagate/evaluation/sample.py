"""Assessment start-states drawn from a base policy's rollouts, as the paper does (section 4:
"sampling 5 states from rollouts of a base RL policy")."""

from __future__ import annotations

from typing import Any

import jax

from evagate.envs.base import EnvAdapter
from evagate.envs.unroll import unroll_batch
from evagate.errors import InputError
from evagate.nets.policy import Policy


def sample_start_states(
    env: EnvAdapter, policy: Policy, policy_params: Any, key: jax.Array, k: int, episodes: int, steps: int
) -> Any:
    """k visits drawn without replacement, uniformly among the live steps of `episodes` rollouts
    of `steps` steps from mu (two episodes can visit the same state, so with a deterministic
    policy and env, use one). -> a batched state pytree `[k, ...]`."""
    params = env.default_params()
    reset_key, rollout_key, choice_key = jax.random.split(key, 3)

    def rollouts(policy_params, reset_keys, roll_keys):
        obs, state = jax.vmap(lambda k: env.reset(k, params))(reset_keys)
        act = lambda o, act_key: (policy.action(policy_params, o, act_key), None)
        return unroll_batch(env, params, act, obs, state, roll_keys, steps, lambda step: (step.state, step.alive))

    # The parameters are an argument, not a closure: restored arrays are numpy, and a traced
    # index into a numpy array fails.
    visited, alive = jax.jit(rollouts)(
        policy_params, jax.random.split(reset_key, episodes), jax.random.split(rollout_key, episodes)
    )  # [episodes, steps, ...], [episodes, steps]
    alive = alive.reshape(-1)
    live = int(alive.sum())
    if live < k:
        raise InputError(
            f"only {live} live state{'s were' if live != 1 else ' was'} visited; ask for fewer than {k} or more --steps",
            field="--k",
        )
    index = jax.random.choice(choice_key, alive.shape[0], (k,), replace=False, p=alive / alive.sum())
    return jax.tree_util.tree_map(lambda leaf: leaf.reshape((-1, *leaf.shape[2:]))[index], visited)
