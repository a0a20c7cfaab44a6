"""What every piece of one EvA-RL update needs and never changes during a run: the config, the
networks, the environments with their params, the assessment start states and the optimisers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax

from evagate.envs.base import EnvAdapter
from evagate.nets.gaussian import GaussianMLPPolicy
from evagate.nets.policy import CategoricalMLPPolicy
from evagate.nets.predictor import TransformerPredictor
from evagate.train.config import TrainConfig, pairing_age, policy_for


@dataclass(frozen=True)
class TrainParts:
    """The static half of training (the traced half is `RunnerState`)."""

    config: TrainConfig
    policy: CategoricalMLPPolicy | GaussianMLPPolicy
    predictor: TransformerPredictor
    deployment: EnvAdapter
    assessment: EnvAdapter
    env_params: Any  # deployment params, with the deployment time limit
    assess_params: Any
    start_states: Any  # [k, ...] stored assessment start states
    start_obs: jax.Array  # [k, *obs] their observations
    policy_tx: optax.GradientTransformation
    predictor_tx: optax.GradientTransformation
    pair_until: int  # episode age up to which the acting policy becomes the episode's pair

    @property
    def k(self) -> int:
        return self.start_obs.shape[0]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.deployment.observation_shape)


def make_parts(config: TrainConfig, deployment: EnvAdapter, assessment: EnvAdapter, start_states: Any) -> TrainParts:
    obs_shape = deployment.observation_shape
    k = jax.tree_util.tree_leaves(start_states)[0].shape[0]
    policy = policy_for(deployment.action_space, obs_shape, config)
    predictor = TransformerPredictor(
        num_states=k,
        observation_shape=obs_shape,
        num_heads=config.predictor_heads,
        hidden_dim=config.predictor_hidden,
        num_layers=config.predictor_layers,
    )
    assess_params = assessment.default_params()
    start_obs = jax.vmap(lambda s: assessment.reset_to(s, assess_params)[0])(start_states).astype(jnp.float32)

    def schedule(count):
        if not config.anneal_lr:
            return config.lr
        return config.lr * (1.0 - count / config.num_updates)

    return TrainParts(
        config=config,
        policy=policy,
        predictor=predictor,
        deployment=deployment,
        assessment=assessment,
        env_params=deployment.with_time_limit(deployment.default_params(), config.deployment_horizon),
        assess_params=assess_params,
        start_states=start_states,
        start_obs=start_obs,
        policy_tx=optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(schedule, eps=1e-5)),
        predictor_tx=optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.predictor_lr)),
        pair_until=pairing_age(config),
    )
