"""The gate: `assess(candidate, predictor, suite, seed) -> Report`, and `verify`. No printing.

J_hat is the mean over query states s_D ~ mu_D of V_hat(s_D; Xi_A), where Xi_A is the candidate's
assessment behaviour; the intervals, novelty test, criteria and verdict come from `certify`, `novelty` and `bounds`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evagate.bundle import Bundle
from evagate.errors import EXIT_FAIL, EXIT_PASS, CheckpointError, RuntimeFailure
from evagate.evaluation.measure import (
    LAYOUT_ERRORS,
    SuiteContext,
    check_policy_fits,
    check_predictor_fits,
    measure_behaviour,
    measure_deployment,
    measure_fingerprint,
    measure_queries,
)
from evagate.gate.bounds import query_level, query_margin, zeta_level
from evagate.gate.calibration_record import PROVENANCE_TEXT, Calibration
from evagate.gate.certify import Interval, conformal_interval, decide, interval_notes, lemma_interval
from evagate.gate.novelty import behaviour_novelty
from evagate.gate.trust import NOT_PINNED, check_not_self_judged
from evagate.nets.predictor import predicted_values_fn, uses_fingerprint
from evagate.report.record import (
    CONFORMAL,
    LEMMA,
    AssessmentInfo,
    BaselineInfo,
    CriterionInfo,
    Estimate,
    FileRef,
    GateInfo,
    InDistribution,
    IntervalInfo,
    PinnedBy,
    Report,
    StateReturns,
    Timings,
    VerifyReport,
    provenance,
    suite_info,
)
from evagate.runtime.exported import exported_call
from evagate.runtime.progress import advance


def _predict(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int):
    """Behaviour, query sample and J_hat of the candidate. Keys: one for assessment, one for mu_D."""
    # The callers checked that both bundles fit the suite.
    assert candidate.policy is not None and predictor.predictor is not None
    behaviour_key, query_key = jax.random.split(jax.random.PRNGKey(seed))
    behaviour = measure_behaviour(candidate, ctx, behaviour_key)
    fingerprint = measure_fingerprint(candidate, behaviour.start_obs)
    query_obs, query_compile_s = measure_queries(ctx, query_key)
    args: tuple[Any, ...] = (
        predictor.predictor_params,
        jnp.asarray(behaviour.start_obs, jnp.float32),
        jnp.asarray(behaviour.mean_returns, jnp.float32),
        jnp.asarray(query_obs, jnp.float32),
    )
    if uses_fingerprint(predictor.predictor):
        if fingerprint is None:
            raise CheckpointError(
                f"policy kind '{candidate.policy.kind}' exposes no action distribution, which "
                "this white-box predictor reads",
                file=str(candidate.path),
                field="metadata.policy.kind",
            )
        args = (*args, jnp.asarray(fingerprint, jnp.float32))
    predict = predicted_values_fn(predictor.predictor)
    # A stored export spares tracing the transformer again (the parameters are arguments, so one
    # export serves every predictor of this kind, configuration and shape).
    call = exported_call(
        predict, args, {"kernel": "predictor", "kind": predictor.predictor.kind, "config": predictor.predictor.config()}
    )
    try:
        values = call() if call is not None else predict(*args)
    except LAYOUT_ERRORS as exc:  # raised while tracing: parameters of another layout or shape
        raise CheckpointError(
            f"its parameters do not fit predictor kind '{predictor.predictor.kind}' ({type(exc).__name__})",
            file=str(predictor.path),
            field="predictor",
        ) from None
    values = np.asarray(values, dtype=np.float64)
    j_hat = float(values.mean())
    if not math.isfinite(j_hat):
        raise RuntimeFailure("the predicted value is NaN or infinite", file=str(predictor.path))
    return behaviour, behaviour.compile_s + query_compile_s, j_hat, values, fingerprint


def _estimate(j_hat: float, values: np.ndarray, calibration: Calibration, suite_gate) -> tuple[Estimate, Interval]:
    """Both intervals around J_hat, and the one the suite chose (`lower`/`upper` are its ends)."""
    confidence = suite_gate.confidence
    se, margin = query_margin(values, query_level(confidence))
    zetas = calibration.zeta_bounds(confidence)
    zeta = zetas[suite_gate.zeta_bound]
    intervals = {
        LEMMA: lemma_interval(j_hat, zeta, margin),
        CONFORMAL: conformal_interval(j_hat, calibration, confidence, values),
    }
    chosen = intervals[suite_gate.interval]

    def info(interval):
        return IntervalInfo(half_width=interval.half_width, lower=interval.lower, upper=interval.upper)

    estimate = Estimate(
        j_hat=j_hat,
        zeta=zeta,
        zeta_bound=suite_gate.zeta_bound,
        zeta_bounds=zetas,
        zeta_level=zeta_level(confidence),
        lower=chosen.lower,
        upper=chosen.upper,
        confidence=confidence,
        calibration_policies=calibration.policies,
        method=calibration.method,
        provenance=calibration.provenance,
        provenance_text=PROVENANCE_TEXT[calibration.provenance],
        debiased=calibration.debiased,
        independent_queries=calibration.independent_queries,
        note=calibration.note,
        query_states=len(values),
        query_se=se,
        query_margin=margin,
        query_level=query_level(confidence),
        interval=chosen.kind,
        lemma=info(intervals[LEMMA]),
        conformal=info(intervals[CONFORMAL]),
    )
    return estimate, chosen


def check_own_calibration(candidate: Bundle) -> None:
    """A candidate's own calibration record never judges it, but a malformed one is bad input here
    as it is to `inspect`: one bundle gets one answer, whichever command reads it."""
    if candidate.metadata.calibration is not None:
        Calibration.from_metadata(candidate.metadata.calibration, str(candidate.path))


def assess(
    candidate: Bundle,
    predictor: Bundle,
    ctx: SuiteContext,
    seed: int = 0,
    baseline: Bundle | None = None,
    predictor_pin: PinnedBy = NOT_PINNED,
) -> Report:
    """Run the suite's assessment on `candidate`, predict its deployment value with `predictor`,
    bound the error (Lemma 3.2 or split conformal) and apply the gate's criteria. With `baseline`
    (the deployed policy), the same predictor, seed and query states also estimate the baseline,
    and the candidate's lower end must reach its J_hat minus the suite's `gate.baseline_margin`.
    `predictor_pin` says who pinned the predictor (`evagate.gate.trust`); a candidate is refused as its
    own predictor unless it is pinned."""
    started = time.perf_counter()
    check_not_self_judged(candidate.sha256, predictor.sha256, predictor_pin, str(candidate.path))
    check_policy_fits(candidate, ctx)
    check_own_calibration(candidate)
    check_predictor_fits(predictor, ctx)
    suite = ctx.loaded.suite
    behaviour, compile_s, j_hat, values, fingerprint = _predict(candidate, predictor, ctx, seed)

    calibration = Calibration.from_metadata(predictor.metadata.calibration, str(predictor.path))
    if calibration.policies and calibration.assessment_returns.shape[1] != ctx.k:
        raise CheckpointError(
            f"calibration entries hold {calibration.assessment_returns.shape[1]} assessment returns; "
            f"the suite has {ctx.k} start states",
            file=str(predictor.path),
            field="metadata.calibration.policies",
        )
    novelty = behaviour_novelty(
        behaviour.mean_returns,
        fingerprint,
        calibration,
        suite.gate.novelty_level,
        continuous=ctx.assessment.action_space.kind == "continuous",
    )
    estimate, chosen = _estimate(j_hat, values, calibration, suite.gate)
    baseline_info = None
    if baseline is not None:
        check_policy_fits(baseline, ctx)
        _, _, baseline_j_hat, baseline_values, _ = _predict(baseline, predictor, ctx, seed)
        baseline_estimate, _ = _estimate(baseline_j_hat, baseline_values, calibration, suite.gate)
        baseline_info = BaselineInfo(
            path=str(baseline.path),
            sha256=baseline.sha256,
            j_hat=baseline_j_hat,
            lower=baseline_estimate.lower,
            upper=baseline_estimate.upper,
        )
    decision = decide(
        j_hat,
        chosen,
        novelty,
        suite.gate.rule,
        suite.gate.threshold,
        calibration,
        suite.gate.confidence,
        zeta_bound=suite.gate.zeta_bound,
        accepted_provenance=tuple(suite.gate.accept_calibration),
        baseline_j_hat=baseline_info.j_hat if baseline_info else None,
        margin=suite.gate.baseline_margin,
    )
    notes = interval_notes(suite.gate.rule, chosen, calibration.policies, suite.gate.confidence, suite.gate.zeta_bound)
    if calibration.policies and not calibration.independent_queries:
        notes.append(
            "the calibration record predates independent query draws; its conformal interval adds "
            "the query margin (refresh it with evagate calibrate)"
        )

    returns = behaviour.returns
    return Report(
        verdict="PASS" if decision.passed else "FAIL",
        exit_code=EXIT_PASS if decision.passed else EXIT_FAIL,
        reasons=list(decision.reasons),
        notes=notes,
        criteria=[CriterionInfo(name=c.name, passed=c.passed, message=c.message) for c in decision.criteria],
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        predictor=FileRef(path=str(predictor.path), sha256=predictor.sha256),
        predictor_pin=predictor_pin,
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
        gate=GateInfo(
            rule=suite.gate.rule,
            threshold=suite.gate.threshold,
            interval=suite.gate.interval,
            baseline_margin=suite.gate.baseline_margin,
            baseline=baseline_info,
        ),
        in_distribution=InDistribution(
            score=novelty.score,
            ok=novelty.ok,
            p_value=novelty.p_value,
            level=novelty.level,
            features=novelty.features,
            calibration_policies=novelty.policies,
        ),
        provenance=provenance(seed),
        timings=Timings(total_s=time.perf_counter() - started, compile_s=compile_s),
    )


def predicted_estimate(candidate: Bundle, predictor: Bundle, ctx: SuiteContext, seed: int = 0) -> Estimate:
    """J_hat from the candidate's assessment behaviour and its intervals, without a verdict."""
    check_policy_fits(candidate, ctx)
    check_predictor_fits(predictor, ctx)
    _, _, j_hat, values, _ = _predict(candidate, predictor, ctx, seed)
    calibration = Calibration.from_metadata(predictor.metadata.calibration, str(predictor.path))
    return _estimate(j_hat, values, calibration, ctx.loaded.suite.gate)[0]


def verify(
    candidate: Bundle, ctx: SuiteContext, episodes: int, seed: int = 0, predictor: Bundle | None = None
) -> VerifyReport:
    """Monte Carlo deployment return of `candidate` (the ground truth), beside the prediction."""
    check_policy_fits(candidate, ctx)
    check_own_calibration(candidate)
    # Another stream than assess's, so the truth is not measured on the prediction's query states.
    truth_key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    advance(f"{episodes} Monte Carlo episodes", 0, 1)
    truth = measure_deployment(candidate, ctx, truth_key, episodes)
    advance(f"{episodes} Monte Carlo episodes", 1, 1)
    estimate, covered, covered_by = None, None, {}
    if predictor is not None:
        estimate = predicted_estimate(candidate, predictor, ctx, seed)
        covered = estimate.lower <= truth.value <= estimate.upper
        assert estimate.lemma is not None and estimate.conformal is not None  # _estimate gives both
        covered_by = {
            kind: info.lower <= truth.value <= info.upper
            for kind, info in ((LEMMA, estimate.lemma), (CONFORMAL, estimate.conformal))
        }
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
