"""Population co-learning: perturbed copies of the current policy or of an older snapshot, assessed
and rolled out for whole deployment episodes, so that the predictor sees how assessment returns move
J across policies (see `evagate.train.eva_a2c`). Their triples never enter the policy gradient, the
penalty or the in-run calibration."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from evagate.nets.kinds import noisy_params, perturbed_action
from evagate.train.config import TrainConfig
from evagate.train.parts import TrainParts
from evagate.train.rollouts import assessment_returns, assessment_rollouts, deployment_episodes
from evagate.train.state import Buffer, RunnerState

POPULATION_STREAM = 0x50C0  # folded into the update's key for the population round's randomness


class Perturbation(NamedTuple):
    """How a copy departs from its base policy (all scalars `[]`)."""

    snapshot: jax.Array  # int32: -1 the current policy, else the snapshot slot
    temperature: jax.Array  # logits divided by it, or the Gaussian's std multiplied by it
    epsilon: jax.Array  # probability of acting uniformly at random
    noise: jax.Array  # parameter noise, in leaf standard deviations


def draw_perturbation(key: jax.Array, config: TrainConfig, snapshot_count: jax.Array) -> Perturbation:
    """The current policy or (half the time, once there are snapshots) a uniformly chosen older
    one, with one of: nothing, a temperature, epsilon-mixing or parameter noise."""
    base_key, slot_key, kind_key, size_key = jax.random.split(key, 4)
    filled = jnp.minimum(snapshot_count, config.population_snapshots - 1)  # the newest slot holds the current policy
    older = jax.random.bernoulli(base_key, 0.5) & (filled > 0)
    slot = jnp.where(older, jax.random.randint(slot_key, (), 0, jnp.maximum(filled, 1)), -1)
    kind = jax.random.randint(kind_key, (), 0, 4)  # 0 none, 1 temperature, 2 epsilon, 3 noise
    u = jax.random.uniform(size_key)
    temperature = jnp.where(kind == 1, jnp.exp(u * jnp.log(config.max_temperature)), 1.0)
    epsilon = jnp.where(kind == 2, u * config.max_epsilon, 0.0)
    noise = jnp.where(kind == 3, u * config.max_noise, 0.0)
    return Perturbation(slot.astype(jnp.int32), temperature, epsilon, noise)


def is_population_update(config: TrainConfig, update_index: Any) -> Any:
    """Whether a population round precedes the update with this index."""
    return (update_index % config.population_every) == 0


def population_fields(config: TrainConfig, policy_params: Any, obs_shape: tuple[int, ...], k: int) -> dict[str, Any]:
    """The runner state's population buffer and snapshot ring (none without population co-learning)."""
    if not config.population_copies:
        return {}
    return dict(
        population=Buffer.empty(config.population_slots, config.population_episodes, obs_shape, k),
        snapshots=jax.tree_util.tree_map(
            lambda leaf: jnp.zeros((config.population_snapshots, *leaf.shape), leaf.dtype), policy_params
        ),
        snapshot_count=jnp.int32(0),
    )


def population_round(parts: TrainParts, state: RunnerState) -> RunnerState:
    """Push the current policy as a snapshot, then assess and roll out the round's copies into the
    population buffer. Run before the update of every `population_every`-th update index
    (`is_population_update`); the index is the caller's, so that under a vmap over seeds the round
    stays a branch taken, not a select computed always."""
    config, policy, k = parts.config, parts.policy, parts.k
    # Set by `population_fields` whenever population co-learning is on, the only time this runs.
    assert state.population is not None and state.snapshot_count is not None
    key = jax.random.fold_in(state.key, POPULATION_STREAM)
    slot = state.snapshot_count % config.population_snapshots
    snapshots = jax.tree_util.tree_map(lambda ring, leaf: ring.at[slot].set(leaf), state.snapshots, state.policy_params)
    population = state.population
    for copy_key in jax.random.split(key, config.population_copies):
        draw_key, noise_key, assess_key, episode_key = jax.random.split(copy_key, 4)
        # The snapshot pushed this round is the current policy: draw among the older ones.
        perturbation = draw_perturbation(draw_key, config, state.snapshot_count)
        older = jax.tree_util.tree_map(
            lambda ring: ring[(slot - 1 - perturbation.snapshot) % config.population_snapshots], snapshots
        )
        base = jax.tree_util.tree_map(
            lambda current, old: jnp.where(perturbation.snapshot < 0, current, old), state.policy_params, older
        )
        copy_params = noisy_params(base, perturbation.noise, noise_key)
        act = lambda obs, act_key: perturbed_action(
            policy, copy_params, obs, act_key, perturbation.temperature, perturbation.epsilon
        )
        xi = assessment_returns(assessment_rollouts(parts, copy_params, assess_key, act), config.assessment_gamma)
        query_obs, returns = deployment_episodes(parts, act, episode_key)
        e = config.population_episodes
        population = population.add(
            query_obs, returns, jnp.ones(e, bool), jnp.broadcast_to(xi, (e, k)), jnp.full((e,), state.update, jnp.int32)
        )
    return state.replace(population=population, snapshots=snapshots, snapshot_count=state.snapshot_count + 1)
