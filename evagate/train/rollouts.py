"""Training's policy-in-environment scans: assessment rollouts from the stored start states and
whole deployment episodes (both `evagate.envs.unroll`), and the A2C batch, whose envs reset
automatically and keep each episode's bookkeeping (`evagate.envs.wrappers`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from evagate.envs.unroll import discounted_sum, unroll_batch
from evagate.envs.wrappers import EpisodeStatistics, auto_reset_step, track_episode
from evagate.train.parts import TrainParts
from evagate.train.state import Episodes, RunnerState, Transition

Act = Callable[[jax.Array, jax.Array], jax.Array]  # (obs, key) -> action


class AssessmentRollouts(NamedTuple):
    """`[k, M, H_A, ...]` each: what the policy saw and did from each stored start state."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    alive: jax.Array  # 1 until the step after the episode ended


def assessment_rollouts(parts: TrainParts, params: Any, key: jax.Array, act: Act | None = None) -> AssessmentRollouts:
    """M rollouts of H_A steps of the current policy (or of `act(obs, key)`) from each of the k stored states."""
    config, assessment, assess_params = parts.config, parts.assessment, parts.assess_params
    act = act or (lambda obs, act_key: parts.policy.action(params, obs, act_key))

    k, m = parts.k, config.rollouts_per_state
    obs, state = jax.vmap(lambda stored: assessment.reset_to(stored, assess_params))(parts.start_states)
    # Rollout j from stored state i uses key split(key, (k, M))[i, j]; the k * M rollouts run side by side.
    keys = jax.random.split(key, (k, m))
    obs, state = jax.tree_util.tree_map(lambda leaf: jnp.repeat(leaf, m, axis=0), (obs, state))
    recorded = unroll_batch(
        assessment,
        assess_params,
        lambda o, act_key: (act(o.astype(jnp.float32), act_key), None),
        obs,
        state,
        keys.reshape((k * m, *keys.shape[2:])),
        config.assessment_horizon,
        lambda step: (step.obs.astype(jnp.float32), step.action, step.reward, step.alive.astype(jnp.float32)),
    )
    return AssessmentRollouts(*(leaf.reshape((k, m, *leaf.shape[1:])) for leaf in recorded))


def assessment_returns(rollouts: AssessmentRollouts, gamma: float) -> jax.Array:
    """Xi_A `[k]`: each start state's discounted assessment return, averaged over its M rollouts."""
    assert rollouts.reward.ndim == 3, f"rewards [k, M, H_A], not {rollouts.reward.shape}"
    discounts = gamma ** jnp.arange(rollouts.reward.shape[-1])
    return jnp.sum(rollouts.reward * rollouts.alive * discounts, axis=-1).mean(axis=1)


class StepCarry(NamedTuple):
    """What one A2C batch step hands the next."""

    params: Any  # the acting policy (fixed through the batch)
    xi_returns: jax.Array  # [k] its Xi_A
    update_index: jax.Array  # [] the update the batch belongs to
    env_state: Any  # [N, ...]
    obs: jax.Array  # [N, *obs]
    episodes: Episodes
    start_step: jax.Array  # [N] batch step at which each env's episode started, -1 if before the batch
    step_index: jax.Array  # [] this step's index in the batch


def env_step(parts: TrainParts, carry: StepCarry, key: jax.Array) -> tuple[StepCarry, Transition]:
    """One step of the N envs: act, step, reset the envs that are done, and keep each episode's s_D,
    age, returns and pair (`TrainConfig.assessment_pairing`)."""
    config, deployment, env_params = parts.config, parts.deployment, parts.env_params
    n = config.num_envs
    episodes = carry.episodes
    act_key, env_key, reset_key = jax.random.split(key, 3)
    action, value = parts.policy.sample(carry.params, carry.obs, act_key)
    # a staggered first episode ends at the horizon of its age
    ends = (episodes.age + 1 >= config.deployment_horizon) if config.stagger_episodes else jnp.zeros(n, bool)
    out = jax.vmap(lambda s, a, step_key, rk, end: auto_reset_step(deployment, env_params, s, a, step_key, rk, end))(
        carry.env_state, action, jax.random.split(env_key, n), jax.random.split(reset_key, n), ends
    )
    done = out.done
    reward = out.reward.astype(jnp.float32)
    next_obs = out.obs.astype(jnp.float32)
    if config.keeps_predictor_data:
        pairs_now = episodes.age <= parts.pair_until  # this step's policy becomes the episode's pair
        pair_xi = jnp.where(pairs_now[:, None], carry.xi_returns, episodes.pair_xi)
        pair_policy = jnp.where(pairs_now, carry.update_index, episodes.pair_policy)
        start_obs = jnp.where(done.reshape(done.shape + (1,) * (next_obs.ndim - 1)), next_obs, episodes.start_obs)
    else:  # plain A2C: nothing reads an episode's pair or s_D, so they are not kept
        pair_xi, pair_policy, start_obs = episodes.pair_xi, episodes.pair_policy, episodes.start_obs
    earned, following = track_episode(
        EpisodeStatistics(episodes.age, episodes.discounted, episodes.undiscounted), reward, done, config.gamma
    )
    transition = Transition(
        obs=carry.obs,
        action=action,
        reward=reward,
        done=done,
        value=value,
        age=episodes.age,
        start_step=carry.start_step,
        finished_return=earned.discounted,
        finished_undiscounted=earned.undiscounted,
        counted=episodes.counted,
        pair_xi=pair_xi,
        pair_policy=pair_policy,
    )
    next_episodes = Episodes(
        start_obs=start_obs,
        age=following.age,
        discounted=following.discounted,
        undiscounted=following.undiscounted,
        counted=episodes.counted | done,
        pair_xi=pair_xi,  # a new episode takes its pair at its first step
        pair_policy=pair_policy,
    )
    next_carry = StepCarry(
        params=carry.params,
        xi_returns=carry.xi_returns,
        update_index=carry.update_index,
        env_state=out.state,
        obs=next_obs,
        episodes=next_episodes,
        start_step=jnp.where(done, carry.step_index + 1, carry.start_step),
        step_index=carry.step_index + 1,
    )
    return next_carry, transition


def collect_batch(
    parts: TrainParts, state: RunnerState, xi_returns: jax.Array, key: jax.Array
) -> tuple[StepCarry, Transition]:
    """The A2C batch: `num_steps` env steps of the current policy -> the last carry and the
    transitions `[T, N, ...]`."""
    config = parts.config
    carry = StepCarry(
        params=state.policy_params,
        xi_returns=xi_returns,
        update_index=state.update,
        env_state=state.env_state,
        obs=state.obs,
        episodes=state.episodes,
        start_step=jnp.full((config.num_envs,), -1, jnp.int32),
        step_index=jnp.int32(0),
    )
    return jax.lax.scan(lambda c, k: env_step(parts, c, k), carry, jax.random.split(key, config.num_steps))


def deployment_episodes(parts: TrainParts, act: Act, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Whole episodes of `act(obs, key)` from mu_D, `population_episodes` of them side by side:
    -> start observations `[E, *obs]` and discounted returns `[E]` (the time limit ends each)."""
    config, deployment, env_params = parts.config, parts.deployment, parts.env_params
    e = config.population_episodes
    reset_key, key = jax.random.split(key)
    obs, env_state = jax.vmap(lambda kk: deployment.reset(kk, env_params))(jax.random.split(reset_key, e))
    obs = obs.astype(jnp.float32)

    rewards, alive = unroll_batch(
        deployment,
        env_params,
        lambda o, act_key: (act(o.astype(jnp.float32), act_key), None),
        obs,
        env_state,
        jax.random.split(key, e),
        config.deployment_horizon,
        lambda step: (step.reward.astype(jnp.float32), step.alive),
    )
    return obs, jax.vmap(lambda r, a: discounted_sum(r, a, config.gamma))(rewards, alive)
