"""EvA-RL training: A2C with the predictability penalty and a co-learned predictor (section 3.2,
appendices C and D.1), in PureJaxRL's pattern: `make_train(config, ...)` returns pure functions,
`train(key)` runs the whole thing and can be jitted and vmapped over seeds (on XLA:CPU that
batches the orthogonal initializer's QR, which deadlocked on 2 cores: `driver` initialises seeds
one at a time and vmaps `update`); `init` + `update` are the same computation in pieces, so a
driver can checkpoint between updates and resume. The closure only composes module-level pure
functions, each unbatched (the caller vmaps over seeds): `rollouts` (assessment rollouts, the A2C
batch, deployment episodes), `co_learning` (finished episodes, their buffers, the predictor's fit),
`penalty.penalty_inputs`, `policy_objective` and `population.population_round`.

One update (iteration t of Algorithm 1):
1. Assessment rollouts of the current policy from the k stored start-states (set 1: Xi_A for the
   predictor and the errors; set 2, independent, for the chain-rule scores of Eq. 7).
2. A2C batch: `num_envs x num_steps` steps with automatic resets and the deployment time limit.
   Each env carries its episode's start state s_D ~ mu_D, its age and its discounted return, so a
   finished episode yields one Monte Carlo pair (s_D, g(h_D)) for the predictor's buffer, with the
   Xi_A of the policy it is paired with (`TrainConfig.assessment_pairing`).
3. If the buffer holds enough data: N_pred predictor updates on batches drawn from the data of
   the m newest policies (Eq. 44), then the policy update with the penalty (Eq. 45); else plain A2C.

Population co-learning (`TrainConfig.population_copies` > 0, `evagate.train.population`): the m
newest policies of one run are near-copies of each other, so a predictor fitted on them learns
little about how assessment returns move J across policies, and gives every candidate the run's J.
Every `population_every` updates, `population_copies` perturbed copies of the current policy or of
an older snapshot (logit/std temperature, epsilon-mixing with the uniform policy, parameter noise)
are assessed and rolled out for whole deployment episodes; their (Xi_A, s_D, g(h_D)) triples join
the predictor's fit in a buffer of their own.

The penalty's error e(s_D) = V(s_D) - psi(s_D; Xi_A) uses the critic's V(s_D) for the episode
start of each step (the Monte Carlo return of an episode is only known when it ends, after its
earlier steps' log-probabilities are gone); see `losses.deployment_penalty_score`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import optax

from evagate.envs.base import EnvAdapter
from evagate.nets.gaussian import GaussianMLPPolicy
from evagate.nets.policy import CategoricalMLPPolicy
from evagate.nets.predictor import TransformerPredictor
from evagate.train.co_learning import finished_episodes, predictor_update, psi_and_grad, track_finished
from evagate.train.config import TrainConfig, calibration_slots
from evagate.train.losses import (
    a2c_loss,
    deployment_penalty_score,
    gae_advantages,
    predictability_penalty,
    score_surrogate,
)
from evagate.train.parts import TrainParts, make_parts
from evagate.train.penalty import PenaltyInputs, penalty_inputs
from evagate.train.population import is_population_update, population_fields, population_round
from evagate.train.rollouts import AssessmentRollouts, assessment_returns, assessment_rollouts, collect_batch
from evagate.train.state import Buffer, Episodes, RunnerState, Transition


@dataclass(frozen=True)
class TrainFns:
    config: TrainConfig
    policy: CategoricalMLPPolicy | GaussianMLPPolicy
    predictor: TransformerPredictor
    init: Callable[[jax.Array], RunnerState]
    update: Callable[..., tuple[RunnerState, dict[str, jax.Array]]]  # (state[, beta]) -> (state, metrics)
    train: Callable[[jax.Array], tuple[RunnerState, dict[str, jax.Array]]]
    start_obs: jax.Array = field(repr=False)  # [k, *obs] assessment start observations
    # Population co-learning: state -> state, before each update where `is_population_update`.
    population_round: Callable[[RunnerState], RunnerState] | None = None
    # XLA options to compile `update` and `population_round` with (`update_compiler_options`).
    compiler_options: dict[str, Any] = field(default_factory=dict)


# XLA:CPU hands small matrix products to YNNPACK and spreads Eigen's over threads by default. The
# predictor's products are many and tiny (batch 256 x 11 tokens x 16 features), and single-threaded
# Eigen runs them faster: the EvA-RL update gains 1.25-1.56x on 2 cores, with the same results to
# float32 rounding. An update without the predictor's fit or gradient gains nothing, so it keeps
# the defaults. Measured by `benchmarks/compiler_options.py` (docs/benchmarks.md).
PREDICTOR_CPU_OPTIONS: dict[str, Any] = {
    "xla_cpu_multi_thread_eigen": False,
    "xla_cpu_experimental_ynn_fusion_type": "",
}


def update_compiler_options(config: TrainConfig, backend: str) -> dict[str, Any]:
    """The XLA options for a training update on `backend` ("cpu", "gpu", ...): the predictor's on
    CPU where the update fits the predictor or differentiates it (the penalty), else XLA's defaults."""
    runs_predictor = config.fits_predictor or config.beta > 0  # beta > 0 needs a tracked predictor
    return dict(PREDICTOR_CPU_OPTIONS) if backend == "cpu" and runs_predictor else {}


def init_state(parts: TrainParts, key: jax.Array, frozen_predictor_params: Any = None) -> RunnerState:
    """A run's first state: fresh networks (or the frozen predictor), the N envs reset, empty buffers."""
    config, policy, deployment, n, k = parts.config, parts.policy, parts.deployment, parts.config.num_envs, parts.k
    policy_key, predictor_key, env_key, key = jax.random.split(key, 4)
    policy_params = policy.init(policy_key)
    predictor_params = (
        frozen_predictor_params if frozen_predictor_params is not None else parts.predictor.init(predictor_key)
    )
    obs, env_state = jax.vmap(lambda kk: deployment.reset(kk, parts.env_params))(jax.random.split(env_key, n))
    obs = obs.astype(jnp.float32)
    policy_params = policy.observe(policy_params, obs)  # the normalizer starts from the first states
    if config.stagger_episodes:  # the first episode is cut after horizon - age steps
        age = jax.random.randint(jax.random.fold_in(env_key, 1), (n,), 0, config.deployment_horizon)
        counted = age == 0
    else:
        age, counted = jnp.zeros(n, jnp.int32), jnp.ones(n, bool)
    return RunnerState(
        policy_params=policy_params,
        policy_opt=parts.policy_tx.init(policy_params),
        predictor_params=predictor_params,
        predictor_opt=parts.predictor_tx.init(predictor_params),
        env_state=env_state,
        obs=obs,
        episodes=Episodes(
            obs, age, jnp.zeros(n), jnp.zeros(n), counted, jnp.zeros((n, k)), jnp.full((n,), -1, jnp.int32)
        ),
        buffer=Buffer.empty(config.buffer_policies, config.episodes_per_policy, parts.obs_shape, k),
        calibration=Buffer.empty(calibration_slots(config), config.episodes_per_policy, parts.obs_shape, k),
        key=key,
        update=jnp.int32(0),
        **population_fields(config, policy_params, parts.obs_shape, k),
    )


def policy_objective(
    parts: TrainParts,
    params: Any,
    batch: Transition,
    advantages: jax.Array,
    targets: jax.Array,
    penalty: PenaltyInputs | None,
    score_rollouts: AssessmentRollouts | None,
    beta: Any,
    penalty_on: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The A2C loss of the batch `[T, N, ...]`, plus (with `penalty`) the predictability penalty
    where `penalty_on` -> (loss, its parts)."""
    config, policy = parts.config, parts.policy
    t_steps, n = batch.done.shape
    assert advantages.shape == targets.shape == (t_steps, n), f"advantages [T, N], not {advantages.shape}"
    log_probs, entropies, values = policy.evaluate(params, batch.obs, batch.action)  # [T, N] each
    flat = lambda x: x.reshape((t_steps * n, *x.shape[2:]))
    policy_advantages = flat(advantages)
    # Standardised advantages divide A2C's gradient by sigma_A; the penalty is divided by the same
    # (constant) sigma_A, so beta weighs zeta^2 against J as in the paper's objective J - beta zeta^2.
    advantage_scale = jnp.float32(1.0)
    if config.normalize_advantages:
        advantage_scale = jax.lax.stop_gradient(policy_advantages.std() + 1e-8)
        policy_advantages = (policy_advantages - policy_advantages.mean()) / advantage_scale
    loss, loss_parts = a2c_loss(
        flat(log_probs),
        flat(entropies),
        flat(values),
        policy_advantages,
        flat(targets),
        config.vf_coef,
        config.ent_coef,
    )
    if penalty is not None:
        assert score_rollouts is not None  # drawn whenever the penalty is (config.beta > 0)
        deploy = deployment_penalty_score(
            flat(log_probs), flat(advantages), flat(penalty.errors), flat(penalty.discounts), flat(penalty.step_weights)
        )
        s_logp = policy.evaluate(params, score_rollouts.obs, score_rollouts.action)[0]
        scores = jax.vmap(jax.vmap(lambda lp, r, a: score_surrogate(lp, r, a, config.assessment_gamma)))(
            s_logp, score_rollouts.reward, score_rollouts.alive
        ).mean(axis=1)  # [k]
        surrogate = predictability_penalty(deploy, scores, penalty.weights, beta) / advantage_scale
        loss = loss + jnp.where(penalty_on, surrogate, 0.0)
        # `penalty` is the term of the objective, beta zeta_hat^2; the surrogate only has its gradient
        loss_parts = dict(loss_parts, penalty=beta * penalty.squared_error, penalty_surrogate=surrogate)
    return loss, loss_parts


def batch_advantages(config: TrainConfig, batch: Transition, last_value: jax.Array) -> tuple[jax.Array, jax.Array]:
    """GAE advantages and value targets `[T, N]` of the batch, bootstrapped from V(s_T) `[N]`."""
    return jax.vmap(
        lambda r, v, d, lv: gae_advantages(r, v, d, lv, config.gamma, config.gae_lambda),
        in_axes=(1, 1, 1, 0),
        out_axes=1,
    )(batch.reward, batch.value, batch.done, last_value)


def penalty_active(config: TrainConfig, ready: jax.Array, beta: jax.Array | float | None) -> jax.Array:
    """Whether this update's loss includes the penalty: once the predictor has started (from the
    first update with a frozen, pre-trained predictor: evaluation feedback, Fig. 2), where beta > 0."""
    on = (ready | (not config.co_learn)) if config.beta > 0 else jnp.bool_(False)
    return on & (beta > 0) if beta is not None else on


def assessment_sets(
    parts: TrainParts, params: Any, assess_key: jax.Array, score_key: jax.Array
) -> tuple[AssessmentRollouts | None, AssessmentRollouts | None]:
    """The update's assessment rollouts: set 1 (Xi_A) where anything reads the predictor's data,
    set 2 (the penalty's scores) where beta > 0. Both sets come from one rollout vmapped over
    their two keys: the environment and policy are traced and compiled once, not twice, and each
    set is the rollout its own key gives alone."""
    config = parts.config
    if config.beta > 0:  # the penalty reads both (and keeps_predictor_data holds)
        both = jax.vmap(lambda key: assessment_rollouts(parts, params, key))(jnp.stack([assess_key, score_key]))
        return jax.tree_util.tree_map(lambda x: x[0], both), jax.tree_util.tree_map(lambda x: x[1], both)
    if config.keeps_predictor_data:
        return assessment_rollouts(parts, params, assess_key), None
    return None, None


def update_step(
    parts: TrainParts, state: RunnerState, beta: jax.Array | float | None = None
) -> tuple[RunnerState, dict[str, jax.Array]]:
    """One update (iteration t of Algorithm 1). `beta` (traced, for a sweep vmapped over beta)
    replaces `config.beta`; the penalty's computation is compiled in when `config.beta > 0`, so a
    sweep sets it to its largest beta, and a cell with beta 0 adds a penalty of exactly 0."""
    config, policy = parts.config, parts.policy
    beta_value = config.beta if beta is None else beta
    key, assess_key, score_key, step_key, pred_key, draw_key = jax.random.split(state.key, 6)
    params = state.policy_params

    # 1. Assessment behaviour Xi_A (set 1) and, independently, trajectories for the scores (set 2).
    xi_rollouts, score_rollouts = assessment_sets(parts, params, assess_key, score_key)
    if xi_rollouts is not None:
        xi_returns = assessment_returns(xi_rollouts, config.assessment_gamma)  # [k]
    else:  # plain A2C: nothing reads Xi_A
        xi_returns = jnp.zeros(parts.k)

    # 2. The A2C batch, its advantages and its finished episodes.
    carry, batch = collect_batch(parts, state, xi_returns, step_key)
    advantages, targets = batch_advantages(config, batch, policy.value(params, carry.obs))  # [T, N]
    finished = finished_episodes(batch, state.episodes, config.episodes_per_policy)
    predictor_mae, buffer, calibration = track_finished(parts, state, finished)
    ready = buffer.valid.sum() >= config.warmup_samples

    # 3a. Predictor updates (Eq. 44), then 3b. the penalty's inputs with the updated predictor
    # (Eq. 45 uses phi_{t+1}).
    predictor_params, predictor_opt, pred_losses, did_fit = predictor_update(parts, state, buffer, ready, pred_key)
    penalty_on = penalty_active(config, ready, beta)
    penalty = None
    if config.beta > 0:
        penalty = penalty_inputs(
            lambda obs: policy.value(params, obs),
            lambda obs: psi_and_grad(parts, predictor_params, xi_returns, obs),
            batch,
            state.episodes,
            draw_key,
            config.penalty_starts,
            config.gamma,
        )

    # 3c. The policy update.
    def objective(p):
        return policy_objective(parts, p, batch, advantages, targets, penalty, score_rollouts, beta_value, penalty_on)

    (loss, loss_parts), grads = jax.value_and_grad(objective, has_aux=True)(params)
    updates, policy_opt = parts.policy_tx.update(grads, state.policy_opt, params)
    # The normalizer carries no gradient (its Adam update is 0); it moves by the batch instead.
    new_params = policy.observe(optax.apply_updates(params, updates), batch.obs)

    metrics = {
        "update": state.update,
        "env_steps": (state.update + 1) * config.num_envs * config.num_steps,
        "episodic_return": finished.mean_return,
        "episodes": finished.ended,
        "predictor_mae": predictor_mae,
        "predictor_loss": pred_losses.mean(),
        "predictor_active": did_fit,
        "buffer_pairs": buffer.valid.sum(),  # against warmup_samples: why a predictor has not started
        "penalty_active": penalty_on,
        "loss": loss,
        **loss_parts,
    }
    if penalty is not None:
        metrics.update(penalty_starts=penalty.starts_drawn, episode_starts=penalty.starts_total)
    new_state = state.replace(
        policy_params=new_params,
        policy_opt=policy_opt,
        predictor_params=predictor_params,
        predictor_opt=predictor_opt,
        env_state=carry.env_state,
        obs=carry.obs,
        episodes=carry.episodes,
        buffer=buffer,
        calibration=calibration,
        key=key,
        update=state.update + 1,
    )
    return new_state, metrics


def make_train(
    config: TrainConfig,
    deployment: EnvAdapter,
    assessment: EnvAdapter,
    start_states: Any,
    frozen_predictor_params: Any = None,
) -> TrainFns:
    """Build `init(key)`, `update(state)` and `train(key)` for one seed (vmap them for several)."""
    if not config.co_learn and config.track_predictor and frozen_predictor_params is None:
        raise ValueError("a frozen predictor needs its pre-trained parameters")
    parts = make_parts(config, deployment, assessment, start_states)

    def init(key: jax.Array) -> RunnerState:
        return init_state(parts, key, frozen_predictor_params)

    def update(state: RunnerState, beta: jax.Array | float | None = None) -> tuple[RunnerState, dict[str, jax.Array]]:
        return update_step(parts, state, beta)

    def population(state: RunnerState) -> RunnerState:
        return population_round(parts, state)

    def train(key: jax.Array) -> tuple[RunnerState, dict[str, jax.Array]]:
        def one(state, index):
            if config.population_copies:
                state = jax.lax.cond(is_population_update(config, index), population, lambda st: st, state)
            return update(state)

        return jax.lax.scan(one, init(key), jnp.arange(config.num_updates))

    return TrainFns(
        config,
        parts.policy,
        parts.predictor,
        init,
        update,
        train,
        parts.start_obs,
        population if config.population_copies else None,
        update_compiler_options(config, jax.default_backend()),
    )
