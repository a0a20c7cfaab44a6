"""The gate: `assess(candidate, predictor, suite, seed) -> Report`, and `verify`. No printing.

J_hat is the mean over query states s_D ~ mu_D of V_hat(s_D; Xi_A), where Xi_A is the candidate's
assessment behaviour; the bound and the verdict come from `certify`.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle
from evagate.certify import ErrorBound, decide, error_bound, query_margin, range_check
from evagate.errors import EXIT_FAIL, EXIT_PASS, RuntimeFailure
from evagate.measure import (
    SuiteContext,
    check_policy_fits,
    check_predictor_fits,
    measure_behaviour,
    measure_deployment,
    measure_queries,
)
from evagate.predictor import predicted_values_fn
from evagate.report.record import (
    AssessmentInfo,
    Estimate,
    FileRef,
    GateInfo,
    InDistribution,
    Report,
    StateReturns,
    Timings,
    VerifyReport,
    provenance,
    suite_info,
)


def _calibration(predictor: Bundle) -> tuple[np.ndarray, np.ndarray, str, str]:
    """Calibration policies' squared errors `[n]` and assessment returns `[n, k]`, method, note."""
    calibration = predictor.metadata.calibration or {}
    entries = calibration.get("policies", [])
    squared = np.asarray([entry["squared_error"] for entry in entries], dtype=np.float64)
    returns = np.asarray([entry["assessment_returns"] for entry in entries], dtype=np.float64)
    return squared, returns.reshape(len(entries), -1), calibration.get("method", "none"), calibration.get("note", "")


def _predict(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int):
    """Behaviour, query sample and J_hat of the candidate. Keys: one for assessment, one for mu_D."""
    behaviour_key, query_key = jax.random.split(jax.random.PRNGKey(seed))
    behaviour = measure_behaviour(candidate, ctx, behaviour_key)
    query_obs, query_compile_s = measure_queries(ctx, query_key)
    values = predicted_values_fn(predictor.predictor)(
        predictor.predictor_params,
        jnp.asarray(behaviour.start_obs, jnp.float32),
        jnp.asarray(behaviour.mean_returns, jnp.float32),
        jnp.asarray(query_obs, jnp.float32),
    )
    values = np.asarray(values, dtype=np.float64)
    j_hat = float(values.mean())
    if not math.isfinite(j_hat):
        raise RuntimeFailure("the predicted value is NaN or infinite", file=str(predictor.path))
    return behaviour, behaviour.compile_s + query_compile_s, j_hat, values


def _estimate(j_hat: float, values: np.ndarray, bound: ErrorBound, confidence: float, note: str) -> Estimate:
    se, margin = query_margin(values, confidence)
    return Estimate(
        j_hat=j_hat,
        zeta=bound.zeta,
        lower=j_hat - bound.zeta - margin,
        upper=j_hat + bound.zeta + margin,
        confidence=confidence,
        calibration_policies=bound.calibration_policies,
        method=bound.method,
        note=note,
        query_states=len(values),
        query_se=se,
        query_margin=margin,
    )


def assess(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int = 0) -> Report:
    """Run the suite's assessment on `candidate`, predict its deployment value with `predictor`,
    bound the error (Lemma 3.2) and apply the gate rule."""
    started = time.perf_counter()
    check_policy_fits(candidate, ctx)
    check_predictor_fits(predictor, ctx)
    suite = ctx.loaded.suite
    behaviour, compile_s, j_hat, values = _predict(candidate, predictor, ctx, seed)

    squared, calibration_returns, method, note = _calibration(predictor)
    bound = error_bound(squared, suite.gate.confidence, method)
    in_range = range_check(behaviour.mean_returns, calibration_returns)
    estimate = _estimate(j_hat, values, bound, suite.gate.confidence, note)
    decision = decide(j_hat, bound, in_range, suite.gate.rule, suite.gate.threshold, estimate.query_margin)
    reasons = list(decision.reasons)
    if method == "in-sample":
        reasons.append(f"note: zeta is measured on the {bound.calibration_policies} fitting policies, not held-out ones")

    returns = behaviour.returns
    return Report(
        verdict="PASS" if decision.passed else "FAIL",
        exit_code=EXIT_PASS if decision.passed else EXIT_FAIL,
        reasons=reasons,
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        predictor=FileRef(path=str(predictor.path), sha256=predictor.sha256),
        assessment=AssessmentInfo(
            k=ctx.k,
            horizon=suite.assessment.horizon,
            gamma=suite.assessment.gamma,
            rollouts_per_state=suite.assessment.rollouts_per_state,
            env=ctx.assessment.env_id,
            returns=[
                StateReturns(state=i, mean=float(row.mean()), std=float(row.std())) for i, row in enumerate(returns)
            ],
        ),
        estimate=estimate,
        gate=GateInfo(rule=suite.gate.rule, threshold=suite.gate.threshold),
        in_distribution=InDistribution(score=in_range.score, ok=in_range.ok),
        provenance=provenance(seed),
        timings=Timings(total_s=time.perf_counter() - started, compile_s=compile_s),
    )


def predicted_estimate(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int = 0) -> Estimate:
    """J_hat from the candidate's assessment behaviour and its Lemma 3.2 interval, without a verdict."""
    check_policy_fits(candidate, ctx)
    check_predictor_fits(predictor, ctx)
    _, _, j_hat, values = _predict(candidate, predictor, ctx, seed)
    squared, _, method, note = _calibration(predictor)
    confidence = ctx.loaded.suite.gate.confidence
    return _estimate(j_hat, values, error_bound(squared, confidence, method), confidence, note)


def verify(
    candidate: Bundle, ctx: SuiteContext, episodes: int, seed: int = 0, predictor: Bundle | None = None
) -> VerifyReport:
    """Monte Carlo deployment return of `candidate` (the ground truth), beside the prediction."""
    check_policy_fits(candidate, ctx)
    # Another stream than assess's, so the truth is not measured on the prediction's query states.
    truth_key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    truth = measure_deployment(candidate, ctx, truth_key, episodes)
    estimate, covered = None, None
    if predictor is not None:
        estimate = predicted_estimate(candidate, predictor, ctx, seed)
        covered = estimate.lower <= truth.value <= estimate.upper
    return VerifyReport(
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        episodes=episodes,
        j_mc=truth.value,
        j_mc_se=truth.standard_error,
        estimate=estimate,
        predictor=FileRef(path=str(predictor.path), sha256=predictor.sha256) if predictor else None,
        covered=covered,
        provenance=provenance(seed),
    )
