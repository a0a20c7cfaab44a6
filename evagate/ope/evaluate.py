"""OPE of a bundle's policy on logged data: every estimator with a bootstrap interval.

The estimand is the suite's J: discounted by the deployment gamma over the deployment horizon,
from mu_D. Data logged with a longer horizon are cut to the suite's; shorter data cannot estimate
it and are refused.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path
from typing import cast

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle
from evagate.errors import InputError, RuntimeFailure
from evagate.evaluation.measure import SuiteContext, check_policy_runs_in
from evagate.nets.policy import DiscretePolicy, shared_kernel_form
from evagate.ope.bootstrap import Interval, interval_from_resamples, resample_chunks, resample_weights
from evagate.ope.data import LoggedData
from evagate.ope.doubly_robust import doubly_robust, weighted_doubly_robust
from evagate.ope.fqe import FQEConfig, fqe_estimate, fqe_mlp, state_values
from evagate.ope.importance import (
    log_cumulative_weights,
    per_decision_is,
    step_log_ratios,
    trajectory_is,
    weighted_is,
    weighted_per_decision_is,
)
from evagate.report.record import FileRef, FQERecord, OPEEstimate, OPEReport, provenance, suite_info
from evagate.runtime.progress import advance

IMPORTANCE = {"tis": trajectory_is, "wis": weighted_is, "pdis": per_decision_is, "wpdis": weighted_per_decision_is}
MODEL_BASED = ("fqe", "dr", "wdr")
ESTIMATORS = (*IMPORTANCE, *MODEL_BASED)


@flax.struct.dataclass
class OPEInputs:
    """The logged data as the estimators take it, `[N, T]` (padded by the package's convention).
    A pytree passed to jitted functions as an argument: closed over, its arrays would become
    constants that XLA spends seconds folding."""

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    mask: jax.Array
    log_ratios: jax.Array  # log pi(a_t|s_t) - log pi_b(a_t|s_t), 0 past the end
    policy_probs: jax.Array  # [N, T, C] weights of the candidate actions: pi(. | s_t), or 1 / C
    candidate_actions: jax.Array | None  # [N, T, C, A] samples of pi(. | s_t) (continuous actions)
    gamma: float = flax.struct.field(pytree_node=False)


# Continuous actions: V(s) = E_{a ~ pi} Q(s, a) by this many samples per logged state, drawn once.
CANDIDATE_ACTIONS = 4


def parse_estimators(text: str) -> tuple[str, ...]:
    # each once, in the order first named
    names = tuple(dict.fromkeys(name.strip().lower() for name in text.split(",") if name.strip()))
    unknown = [name for name in names if name not in ESTIMATORS]
    if unknown or not names:
        raise InputError(
            f"unknown estimator(s) {unknown or text!r}; choose from {', '.join(ESTIMATORS)}", field="--estimators"
        )
    return names


def check_data_fits(data: LoggedData, ctx: SuiteContext, data_path: str) -> None:
    env = ctx.deployment
    where = dict(file=data_path)
    if data.env != env.env_id:
        raise InputError(f"was logged in {data.env}, the suite deploys in {env.env_id}", **where, field="env")
    if tuple(data.obs.shape[2:]) != env.observation_shape:
        raise InputError(
            f"observation shape {list(data.obs.shape[2:])} differs from {env.env_id}'s {list(env.observation_shape)}",
            **where,
            field="obs",
        )
    if env.action_space.kind == "continuous":
        if not data.continuous or tuple(data.actions.shape[2:]) != env.action_space.shape:
            raise InputError(
                f"actions of shape {list(data.actions.shape[2:])} do not fit {env.env_id}'s continuous "
                f"actions {list(env.action_space.shape)}",
                **where,
                field="actions",
            )
    elif data.continuous:
        raise InputError(f"continuous actions, but {env.env_id}'s are discrete", **where, field="actions")
    else:
        n = env.action_space.n
        assert n is not None  # a discrete action space has its number of actions
        if data.actions.min() < 0 or data.actions.max() >= n:
            raise InputError(f"actions must lie in 0..{n - 1}", **where, field="actions")
    horizon = ctx.loaded.suite.deployment.horizon
    if data.horizon < horizon:
        raise InputError(
            f"horizon {data.horizon} is shorter than the suite's deployment horizon {horizon}: "
            "J over the suite's horizon cannot be estimated",
            **where,
            field="horizon",
        )


def prepare(bundle: Bundle, ctx: SuiteContext, data: LoggedData) -> OPEInputs:
    """pi(. | s_t) at every logged state and the ratios, on the suite's horizon."""
    check_policy_runs_in(bundle, ctx.deployment)
    horizon = ctx.loaded.suite.deployment.horizon
    lengths = np.minimum(data.lengths, horizon)
    t = min(data.actions.shape[1], horizon)
    mask = jnp.asarray(np.arange(t)[None, :] < lengths[:, None])
    obs = jnp.asarray(data.obs[:, :t], jnp.float32)
    rewards = jnp.where(mask, jnp.asarray(data.rewards[:, :t]), 0.0)
    gamma = ctx.loaded.suite.deployment.gamma
    if data.continuous:
        return _prepare_continuous(bundle, data, obs, mask, rewards, t, gamma)
    # The parameters are an argument, not a closure: restored arrays are numpy, and a traced index
    # into a numpy array (a tabular policy's lookup) fails.
    policy = cast(DiscretePolicy, bundle.policy)  # present (checked above); every discrete kind has action_probs
    per_step = jax.vmap(jax.vmap(policy.action_probs, in_axes=(None, 0)), in_axes=(None, 0))
    policy_probs = jax.jit(per_step)(bundle.policy_params, obs)
    _check_defined(np.all(np.isfinite(np.asarray(policy_probs)), axis=-1), mask, bundle)
    actions = jnp.asarray(data.actions[:, :t])
    taken = jnp.take_along_axis(policy_probs, actions[..., None], axis=-1)[..., 0]
    assert data.behaviour_probs is not None  # discrete data hold behaviour_probs (load_logged checks)
    log_ratios = step_log_ratios(jnp.log(taken), jnp.log(jnp.asarray(data.behaviour_probs[:, :t])), mask)
    return OPEInputs(obs, actions, rewards, mask, log_ratios, policy_probs, None, gamma)


def _prepare_continuous(bundle: Bundle, data: LoggedData, obs, mask, rewards, t: int, gamma: float) -> OPEInputs:
    """Log-ratios log pi - log pi_b (never exponentiated one step at a time: two narrow Gaussians'
    densities differ by more than float32's range) and, for FQE's V, C actions sampled from pi at every state
    (a fixed key: the same data give the same estimate)."""
    actions = jnp.asarray(data.actions[:, :t])
    policy, params = shared_kernel_form(bundle.policy, bundle.policy_params)
    log_pi, candidates = _continuous_policy_fn(policy)(params, obs, actions, jax.random.PRNGKey(0))
    defined = ~np.isnan(np.asarray(log_pi)) & np.all(np.isfinite(np.asarray(candidates)), axis=(-2, -1))
    _check_defined(defined, mask, bundle)
    assert data.behaviour_log_probs is not None  # continuous data hold behaviour_log_probs (load_logged checks)
    log_behaviour = jnp.asarray(data.behaviour_log_probs[:, :t])
    log_ratios = step_log_ratios(log_pi, log_behaviour, mask)
    weights = jnp.full(candidates.shape[:3], 1.0 / CANDIDATE_ACTIONS, jnp.float32)
    return OPEInputs(obs, actions, rewards, mask, log_ratios, weights, candidates, gamma)


def _check_defined(defined: np.ndarray, mask: jax.Array, bundle: Bundle) -> None:
    """The evaluated policy's distribution is defined (finite) at every logged step `[N, T]`: where
    it is NaN its importance weights and FQE's values are too, which the estimators would take for
    weights of zero (`evagate.nets.kinds.defined_action` is the rollouts' twin of this check)."""
    logged = np.asarray(mask)
    bad = int(np.sum(logged & ~defined))
    if bad:
        raise RuntimeFailure(
            f"the policy's action distribution is NaN or infinite at {bad} of {int(logged.sum())} logged steps: "
            "its value cannot be estimated from them",
            file=str(bundle.path),
        )


@functools.cache
def _continuous_policy_fn(policy):
    """Jitted once per policy kind: `(params, obs [N, T, D], actions [N, T, A], key) -> (log pi [N, T],
    candidate actions [N, T, C, A])`."""

    def evaluated(params, obs, actions, key):
        log_pi = policy.log_prob(params, obs, actions)
        keys = jax.random.split(key, CANDIDATE_ACTIONS)
        candidates = jax.vmap(lambda k: policy.sample(params, obs, k)[0], out_axes=2)(keys)
        return log_pi, candidates

    return jax.jit(evaluated)


def model_based_estimates(
    inputs: OPEInputs, weights: jax.Array, key: jax.Array, config: FQEConfig
) -> dict[str, jax.Array]:
    """FQE, and DR / WDR on FQE's Q, fitted on the trajectories as weighted by `weights [N]`."""
    fitted = fqe_mlp(
        inputs.obs,
        inputs.actions,
        inputs.rewards,
        inputs.mask,
        inputs.policy_probs,
        inputs.gamma,
        weights,
        key,
        config,
        inputs.candidate_actions,
    )
    q_all = jnp.where(inputs.mask[..., None], fitted.at_candidates(inputs.obs), 0.0)
    q_taken = jnp.where(inputs.mask, fitted.at_actions(inputs.obs, inputs.actions), 0.0)
    values = state_values(q_all, inputs.policy_probs, inputs.mask)
    return {
        "fqe": fqe_estimate(q_all, inputs.policy_probs, inputs.mask, weights),
        "dr": doubly_robust(inputs.log_ratios, inputs.rewards, q_taken, values, inputs.gamma, weights),
        "wdr": weighted_doubly_robust(inputs.log_ratios, inputs.rewards, q_taken, values, inputs.gamma, weights),
        "backups": fitted.run.backups,
        "converged": fitted.run.converged,
    }


@functools.cache
def _importance_fn(name: str):
    """`(inputs, weights [N]) -> []`, jitted once per estimator (vmapped over resamples by the caller)."""
    return jax.jit(lambda inputs, weights: IMPORTANCE[name](inputs.log_ratios, inputs.rewards, inputs.gamma, weights))


@functools.cache
def _model_fn(config: FQEConfig):
    return jax.jit(lambda inputs, weights, key: model_based_estimates(inputs, weights, key, config))


@functools.cache
def model_refits_fn(config: FQEConfig):
    """Jitted `(inputs, weights [R, N], key) -> {"fqe", "dr", "wdr", "backups", "converged": [R]}`.
    One FQE refit per resample serves FQE, DR and WDR, each from its own initialisation (a
    shared one would leave the initialisation's variance out of the interval); lax.map keeps one
    fit in memory at a time."""

    def refits(inputs, weights, key):
        keys = jax.random.split(key, weights.shape[0])
        return jax.lax.map(lambda wk: model_based_estimates(inputs, wk[0], wk[1], config), (weights, keys))

    return jax.jit(refits)


def _keys(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(importance resamples, FQE fit, model resamples): one derivation, so point estimates and
    intervals use the same fit."""
    is_key, model_key = jax.random.split(key)
    fit_key, resample_key = jax.random.split(model_key)
    return is_key, fit_key, resample_key


def point_estimates(
    inputs: OPEInputs, estimators: tuple[str, ...], key: jax.Array, fqe: FQEConfig = FQEConfig()
) -> dict[str, float]:
    """Each estimator's value on the data as logged (no bootstrap)."""
    return point_estimates_and_convergence(inputs, estimators, key, fqe)[0]


def point_estimates_and_convergence(
    inputs: OPEInputs, estimators: tuple[str, ...], key: jax.Array, fqe: FQEConfig = FQEConfig()
) -> tuple[dict[str, float], FQERecord | None]:
    """`point_estimates` and how FQE's fit ended (None without a model-based estimator)."""
    ones = jnp.ones(inputs.actions.shape[0], jnp.float32)
    _, fit_key, _ = _keys(key)
    values = {name: float(_importance_fn(name)(inputs, ones)) for name in estimators if name in IMPORTANCE}
    convergence = None
    if any(name in MODEL_BASED for name in estimators):
        model = jax.device_get(_model_fn(fqe)(inputs, ones, fit_key))
        values.update({name: float(model[name]) for name in estimators if name in MODEL_BASED})
        convergence = FQERecord(backups=int(model["backups"]), converged=bool(model["converged"]))
    return {name: values[name] for name in estimators}, convergence


def off_policy_estimates(
    inputs: OPEInputs,
    estimators: tuple[str, ...],
    key: jax.Array,
    confidence: float,
    resamples: int = 1000,
    model_resamples: int = 20,
    fqe: FQEConfig = FQEConfig(),
) -> tuple[dict[str, Interval], FQERecord | None]:
    """Each estimator's point estimate and percentile-bootstrap interval, and how FQE's fits ended
    (None without a model-based estimator). The importance-sampling family resamples trajectories
    `resamples` times; FQE, DR and WDR refit FQE on each of `model_resamples` resamples (the same
    fits serve all three), so their interval includes the model's own variance."""
    n = inputs.actions.shape[0]
    is_key, fit_key, resample_key = _keys(key)
    model_based = any(name in MODEL_BASED for name in estimators)
    stages = 2 + model_based  # one jitted call each: the bar moves between them
    stage = "off-policy evaluation (point estimates, bootstrap" + (", FQE refits)" if model_based else ")")
    advance(stage, 0, stages)
    points, convergence = point_estimates_and_convergence(inputs, estimators, key, fqe)
    advance(stage, 1, stages)
    spread: dict[str, np.ndarray] = {}
    importance = [name for name in estimators if name in IMPORTANCE]
    chunks: dict[str, list[np.ndarray]] = {name: [] for name in importance}
    for importance_weights in resample_chunks(is_key, n, resamples) if importance else ():
        for name in importance:
            values = jax.vmap(_importance_fn(name), in_axes=(None, 0))(inputs, importance_weights)
            chunks[name].append(np.asarray(values))
    spread.update({name: np.concatenate(chunks[name]) for name in importance})
    if model_based:
        advance(stage, 2, stages)
        refits = jax.device_get(
            model_refits_fn(fqe)(inputs, resample_weights(resample_key, n, model_resamples), fit_key)
        )
        spread.update({name: np.asarray(refits[name]) for name in estimators if name in MODEL_BASED})
        assert convergence is not None
        convergence = convergence.model_copy(
            update={"refits": model_resamples, "refits_converged": int(np.sum(refits["converged"]))}
        )
    intervals = {name: interval_from_resamples(points[name], spread[name], confidence) for name in estimators}
    advance(stage, stages, stages)
    return intervals, convergence


def effective_sample_size(log_ratios: jax.Array) -> float:
    """(sum_i W_i)^2 / sum_i W_i^2 of the trajectory-wise weights W_i = prod_t rho_t: how many
    on-policy trajectories the logged ones are worth to TIS (N when pi = pi_b). Scale-free, so it
    is computed from the log-weights with the largest divided out."""
    log_w = np.asarray(log_cumulative_weights(log_ratios)[:, -1], np.float64)
    finite = np.isfinite(log_w)
    if not finite.any():
        return 0.0
    w = np.where(finite, np.exp(log_w - log_w[finite].max()), 0.0)
    return float(w.sum() ** 2 / (w**2).sum())


LOW_ESS_SHARE, LOW_ESS_COUNT = 0.1, 10  # fewer effective trajectories than both: a warning
COARSE_REFITS = 100  # a percentile interval over fewer refits than this is coarse


def ope_warnings(
    estimators: tuple[str, ...], trajectories: int, ess: float, model_resamples: int, fqe: FQERecord | None
) -> list[str]:
    """What a reader of these estimates must know: importance weights carried by a few
    trajectories, coarse model-based intervals, an FQE fit that did not converge."""
    warnings = []
    weighted = [name.upper() for name in estimators if name in IMPORTANCE or name in ("dr", "wdr")]
    if weighted and ess < max(LOW_ESS_COUNT, LOW_ESS_SHARE * trajectories):
        warnings.append(
            f"the importance weights' effective sample size is {ess:.1f} of {trajectories} trajectories: "
            f"{' and '.join(weighted)} rest on about {ess:.0f} of them (log more data, or data closer to the "
            "evaluated policy)"
        )
    model = [name.upper() for name in estimators if name in MODEL_BASED]
    if model and model_resamples < COARSE_REFITS:
        warnings.append(
            f"the {', '.join(model)} intervals are percentile intervals over {model_resamples} FQE refits: coarse, "
            "their ends near the smallest and largest refit (--model-resamples sets the count)"
        )
    if fqe is not None and not fqe.converged:
        warnings.append(f"FQE did not converge in {fqe.backups} Bellman backups: its estimate was still moving")
    if fqe is not None and fqe.refits_converged < fqe.refits:
        model = [name.upper() for name in estimators if name in MODEL_BASED]
        warnings.append(
            f"{fqe.refits - fqe.refits_converged} of {fqe.refits} FQE refits did not converge: the "
            f"{', '.join(model)} intervals, drawn from the refits, are not reliable"
        )
    return warnings


def ope_report(
    candidate: Bundle,
    ctx: SuiteContext,
    data: LoggedData,
    data_path: str,
    estimators: tuple[str, ...],
    seed: int = 0,
    resamples: int = 1000,
    model_resamples: int = 20,
) -> OPEReport:
    """Every requested estimator of the candidate's J from `data`, with provenance."""
    check_data_fits(data, ctx, data_path)
    inputs = prepare(candidate, ctx, data)
    confidence = ctx.loaded.suite.gate.confidence
    intervals, convergence = off_policy_estimates(
        inputs, estimators, jax.random.PRNGKey(seed), confidence, resamples, model_resamples
    )
    digest = hashlib.sha256(Path(data_path).read_bytes()).hexdigest()
    ess = effective_sample_size(inputs.log_ratios)
    return OPEReport(
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        data=FileRef(path=data_path, sha256=digest),
        trajectories=data.trajectories,
        steps=int(np.asarray(inputs.mask).sum()),
        horizon=ctx.loaded.suite.deployment.horizon,
        gamma=inputs.gamma,
        confidence=confidence,
        effective_sample_size=ess,
        estimates=[
            OPEEstimate(
                estimator=name,
                estimate=i.estimate,
                low=i.low,
                high=i.high,
                resamples=i.resamples,
                undefined_resamples=i.undefined,
                basic_low=i.basic_low,
                basic_high=i.basic_high,
            )
            for name, i in intervals.items()
        ],
        fqe=convergence,
        warnings=ope_warnings(estimators, data.trajectories, ess, model_resamples, convergence),
        provenance=provenance(seed),
    )
