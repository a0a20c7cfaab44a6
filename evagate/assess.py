"""The gate: `assess(candidate, predictor, suite, seed) -> Report`, and `verify`. No printing.

J_hat is the mean over query states s_D ~ mu_D of V_hat(s_D; Xi_A), where Xi_A is the candidate's
assessment behaviour; the intervals, criteria and verdict come from `certify`.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle
from evagate.certify import (
    CONFORMAL,
    LEMMA,
    Calibration,
    Interval,
    conformal_interval,
    decide,
    error_bound,
    lemma_interval,
    query_margin,
    range_check,
)
from evagate.errors import EXIT_FAIL, EXIT_PASS, RuntimeFailure
from evagate.exported import exported_call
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
    BaselineInfo,
    CriterionInfo,
    Estimate,
    FileRef,
    GateInfo,
    InDistribution,
    IntervalInfo,
    Report,
    StateReturns,
    Timings,
    VerifyReport,
    provenance,
    suite_info,
)


def _predict(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int):
    """Behaviour, query sample and J_hat of the candidate. Keys: one for assessment, one for mu_D."""
    behaviour_key, query_key = jax.random.split(jax.random.PRNGKey(seed))
    behaviour = measure_behaviour(candidate, ctx, behaviour_key)
    query_obs, query_compile_s = measure_queries(ctx, query_key)
    args = (predictor.predictor_params, jnp.asarray(behaviour.start_obs, jnp.float32),
            jnp.asarray(behaviour.mean_returns, jnp.float32), jnp.asarray(query_obs, jnp.float32))
    predict = predicted_values_fn(predictor.predictor)
    # A stored export spares tracing the transformer again (the parameters are arguments, so one
    # export serves every predictor of this kind, configuration and shape).
    call = exported_call(predict, args, {"kernel": "predictor", "kind": predictor.predictor.kind,
                                         "config": predictor.predictor.config()})
    values = call() if call is not None else predict(*args)
    values = np.asarray(values, dtype=np.float64)
    j_hat = float(values.mean())
    if not math.isfinite(j_hat):
        raise RuntimeFailure("the predicted value is NaN or infinite", file=str(predictor.path))
    return behaviour, behaviour.compile_s + query_compile_s, j_hat, values


def _estimate(j_hat: float, values: np.ndarray, calibration: Calibration, suite_gate) -> tuple[Estimate, Interval]:
    """Both intervals around J_hat, and the one the suite chose (`lower`/`upper` are its ends)."""
    confidence = suite_gate.confidence
    se, margin = query_margin(values, confidence)
    bound = error_bound(calibration.squared_errors, confidence, calibration.method)
    intervals = {
        LEMMA: lemma_interval(j_hat, bound, margin),
        CONFORMAL: conformal_interval(j_hat, calibration.abs_errors, confidence),
    }
    chosen = intervals[suite_gate.interval]

    def info(interval):
        return IntervalInfo(half_width=interval.half_width, lower=interval.lower, upper=interval.upper)

    estimate = Estimate(
        j_hat=j_hat,
        zeta=bound.zeta,
        lower=chosen.lower,
        upper=chosen.upper,
        confidence=confidence,
        calibration_policies=calibration.policies,
        method=calibration.method,
        note=calibration.note,
        query_states=len(values),
        query_se=se,
        query_margin=margin,
        interval=chosen.kind,
        lemma=info(intervals[LEMMA]),
        conformal=info(intervals[CONFORMAL]),
    )
    return estimate, chosen


def assess(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int = 0,
           baseline: Bundle | None = None) -> Report:
    """Run the suite's assessment on `candidate`, predict its deployment value with `predictor`,
    bound the error (Lemma 3.2 or split conformal) and apply the gate's criteria. With `baseline`
    (the deployed policy), the same predictor, seed and query states also estimate the baseline,
    and the candidate must not be worse than it by more than the suite's `gate.baseline_margin`."""
    started = time.perf_counter()
    check_policy_fits(candidate, ctx)
    check_predictor_fits(predictor, ctx)
    suite = ctx.loaded.suite
    behaviour, compile_s, j_hat, values = _predict(candidate, predictor, ctx, seed)

    calibration = Calibration.from_metadata(predictor.metadata.calibration)
    in_range = range_check(behaviour.mean_returns, calibration.assessment_returns)
    estimate, chosen = _estimate(j_hat, values, calibration, suite.gate)
    baseline_info = None
    if baseline is not None:
        check_policy_fits(baseline, ctx)
        _, _, baseline_j_hat, baseline_values = _predict(baseline, predictor, ctx, seed)
        baseline_estimate, _ = _estimate(baseline_j_hat, baseline_values, calibration, suite.gate)
        baseline_info = BaselineInfo(path=str(baseline.path), sha256=baseline.sha256, j_hat=baseline_j_hat,
                                     lower=baseline_estimate.lower, upper=baseline_estimate.upper)
    decision = decide(j_hat, chosen, in_range, suite.gate.rule, suite.gate.threshold,
                      calibration.policies, suite.gate.confidence,
                      baseline_j_hat=baseline_info.j_hat if baseline_info else None, margin=suite.gate.baseline_margin)
    reasons = list(decision.reasons)
    if calibration.method == "in-sample":
        reasons.append(f"note: zeta is measured on the {calibration.policies} fitting policies, not held-out ones")

    returns = behaviour.returns
    return Report(
        verdict="PASS" if decision.passed else "FAIL",
        exit_code=EXIT_PASS if decision.passed else EXIT_FAIL,
        reasons=reasons,
        criteria=[CriterionInfo(name=c.name, passed=c.passed, message=c.message) for c in decision.criteria],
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
        gate=GateInfo(rule=suite.gate.rule, threshold=suite.gate.threshold, interval=suite.gate.interval,
                      baseline_margin=suite.gate.baseline_margin, baseline=baseline_info),
        in_distribution=InDistribution(score=in_range.score, ok=in_range.ok),
        provenance=provenance(seed),
        timings=Timings(total_s=time.perf_counter() - started, compile_s=compile_s),
    )


def predicted_estimate(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int = 0) -> Estimate:
    """J_hat from the candidate's assessment behaviour and its intervals, without a verdict."""
    check_policy_fits(candidate, ctx)
    check_predictor_fits(predictor, ctx)
    _, _, j_hat, values = _predict(candidate, predictor, ctx, seed)
    calibration = Calibration.from_metadata(predictor.metadata.calibration)
    return _estimate(j_hat, values, calibration, ctx.loaded.suite.gate)[0]


def verify(
    candidate: Bundle, ctx: SuiteContext, episodes: int, seed: int = 0, predictor: Bundle | None = None
) -> VerifyReport:
    """Monte Carlo deployment return of `candidate` (the ground truth), beside the prediction."""
    check_policy_fits(candidate, ctx)
    # Another stream than assess's, so the truth is not measured on the prediction's query states.
    truth_key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    truth = measure_deployment(candidate, ctx, truth_key, episodes)
    estimate, covered, covered_by = None, None, {}
    if predictor is not None:
        estimate = predicted_estimate(candidate, predictor, ctx, seed)
        covered = estimate.lower <= truth.value <= estimate.upper
        covered_by = {kind: info.lower <= truth.value <= info.upper
                      for kind, info in ((LEMMA, estimate.lemma), (CONFORMAL, estimate.conformal))}
    return VerifyReport(
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        episodes=episodes,
        j_mc=truth.value,
        j_mc_se=truth.standard_error,
        estimate=estimate,
        predictor=FileRef(path=str(predictor.path), sha256=predictor.sha256) if predictor else None,
        covered=covered,
        covered_by=covered_by,
        provenance=provenance(seed),
    )
