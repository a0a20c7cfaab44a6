"""From a predictor's calibration record to intervals, a novelty test, and a verdict.

What the gate promises is marginal: for a candidate exchangeable with the calibration policies
(drawn from the same population), the interval covers its J with probability >= the suite's
confidence c, and the novelty test refuses such a candidate with probability <= the suite's
`novelty_level`. Nothing is promised for a candidate unlike the calibration population; the
novelty test is there to refuse those. See docs/certification.md.

Lemma 3.2: |J - J_hat| <= zeta + |E_mu V_hat - J_hat|, with zeta^2 the predictor's mean squared
value error on the candidate. Neither term is observable at gate time. The error budget 1 - c is
split by the union bound: zeta_hat bounds the candidate's zeta at 1 - ZETA_SHARE (1 - c), the query
margin bounds the query sample's error at 1 - (1 - ZETA_SHARE)(1 - c), so the interval holds at c.
zeta_hat^2 is, by default, the ceil((n + 1) level)-th smallest calibration squared error (a
distribution-free prediction bound for an exchangeable candidate's zeta^2); the Student-t
prediction bound is reported beside it.

Calibration squared errors are de-biased where each sampled deployment state was rolled out
R >= 2 times: per state (mean g - V_hat)^2 - S^2 / R estimates (V - V_hat)^2 without the return
variance; only the final bound is clipped at 0.

The split-conformal interval uses |J - J_hat| of the calibration policies, with each J_hat computed
exactly as `assess` computes it, on its own independent draw of query states, so the scores carry
the query-sampling error the gate's J_hat has. Its half-width is the ceil((n + 1) c)-th smallest
score. A record that predates independent draws has no such scores: its conformal interval adds the
query margin to the quantile at the split levels instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evagate.gate.bounds import ORDER_STATISTIC, min_policies, order_statistic, query_level, query_margin, zeta_level
from evagate.gate.calibration_record import HELD_OUT, PROVENANCE_TEXT, ZOO, Calibration
from evagate.gate.novelty import Novelty
from evagate.report.format import compared
from evagate.report.record import CONFORMAL, LEMMA


@dataclass(frozen=True)
class Interval:
    kind: str  # LEMMA or CONFORMAL
    half_width: float  # +inf when the calibration set cannot support it
    lower: float
    upper: float


@dataclass(frozen=True)
class Criterion:
    """One gate criterion: JUnit shows each as a test case."""

    name: str
    passed: bool
    message: str


@dataclass(frozen=True)
class Decision:
    passed: bool
    criteria: tuple[Criterion, ...]

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the gate failed: the failed criteria's messages (none on PASS)."""
        return tuple(criterion.message for criterion in self.criteria if not criterion.passed)


def lemma_interval(j_hat: float, zeta: float, margin: float) -> Interval:
    """J_hat ± (zeta_hat + query margin), each at its share of the error budget."""
    half = zeta + margin
    return Interval(LEMMA, half, j_hat - half, j_hat + half)


def conformal_interval(j_hat: float, calibration: Calibration, confidence: float, values: np.ndarray) -> Interval:
    """J_hat ± the split-conformal quantile of the calibration scores."""
    if calibration.independent_queries:
        half = order_statistic(calibration.abs_errors, confidence)
    else:
        half = (
            order_statistic(calibration.abs_errors, zeta_level(confidence))
            + query_margin(values, query_level(confidence))[1]
        )
    return Interval(CONFORMAL, half, j_hat - half, j_hat + half)


def unbounded_reason(kind: str, calibration_policies: int, confidence: float, zeta_bound: str) -> str:
    """Why the `kind` interval is unbounded: how many calibration policies it needs."""
    if kind == CONFORMAL:
        return (
            f"a conformal interval at confidence {confidence:g} needs at least "
            f"{min_policies(confidence)} calibration policies; the predictor has {calibration_policies}"
        )
    if zeta_bound == ORDER_STATISTIC:
        return (
            f"the order-statistic zeta_hat at level {zeta_level(confidence):g} needs at least "
            f"{min_policies(zeta_level(confidence))} calibration policies; the predictor has {calibration_policies}"
        )
    return f"zeta cannot be estimated from {calibration_policies} calibration policy(ies)"


def interval_notes(
    rule: str, interval: Interval, calibration_policies: int, confidence: float, zeta_bound: str
) -> list[str]:
    """What a reader of the intervals must know under the point rule, which does not apply them."""
    if rule != "point":
        return []  # the lower-bound rule's threshold criterion explains its interval itself
    notes = ["the point rule decides on J_hat alone (Eq. 57); the intervals are reported, not applied"]
    if not np.isfinite(interval.half_width):
        notes.append(
            f"the {interval.kind} interval is unbounded: "
            + unbounded_reason(interval.kind, calibration_policies, confidence, zeta_bound)
        )
    return notes


def _novelty_criterion(novelty: Novelty) -> Criterion:
    if novelty.policies == 0:
        return Criterion(
            "in-distribution", False, "the predictor holds no calibration policies: the error bound does not hold"
        )
    detail = (
        f"{novelty.features}, p = {novelty.p_value:.3g} against {novelty.policies} calibration policies, "
        f"level {novelty.level:.3g}"
    )
    if not novelty.ok:
        return Criterion(
            "in-distribution",
            False,
            f"behaviour unlike every calibration policy ({detail}): the error bound does not hold",
        )
    return Criterion("in-distribution", True, f"behaviour like the calibration policies' ({detail})")


def decide(
    j_hat: float,
    interval: Interval,
    novelty: Novelty,
    rule: str,
    threshold: float,
    calibration: Calibration,
    confidence: float,
    zeta_bound: str = ORDER_STATISTIC,
    accepted_provenance: tuple[str, ...] = (ZOO, HELD_OUT),
    baseline_j_hat: float | None = None,
    margin: float = 0.0,
) -> Decision:
    """The gate's criteria; it PASSES iff all of them pass.

    - threshold: `point` PASS iff J_hat > threshold (Eq. 57); `lower-bound` PASS iff the chosen
      interval's lower end >= threshold.
    - in-distribution: the novelty test does not refuse the candidate's behaviour.
    - calibration (lower-bound only): the calibration's provenance is one the suite accepts; by
      default a record made of the predictor's own run or fit is no basis for certifying another policy.
    - baseline (when a baseline's J_hat is given): at least it minus `margin`. Under
      `lower-bound` the candidate's lower end is held against the baseline's J_hat (the candidate
      carries the burden of proof); under `point`, J_hat against J_hat."""
    criteria = []
    if rule == "point":
        passed = j_hat > threshold
        shown, bar = compared(j_hat, threshold)
        criteria.append(
            Criterion("threshold", passed, f"J_hat = {shown} {'>' if passed else '<='} threshold {bar} (point rule)")
        )
    else:
        passed = interval.lower >= threshold
        shown, bar = compared(interval.lower, threshold)
        message = (
            f"lower end of the {interval.kind} interval = {shown} "
            f"{'>=' if passed else '<'} threshold {bar} (lower-bound rule)"
        )
        if math.isinf(interval.half_width):
            message += "; " + unbounded_reason(interval.kind, calibration.policies, confidence, zeta_bound)
        criteria.append(Criterion("threshold", passed, message))

    criteria.append(_novelty_criterion(novelty))

    if rule == "lower-bound":
        ok = calibration.provenance in accepted_provenance
        text = PROVENANCE_TEXT[calibration.provenance]
        criteria.append(
            Criterion(
                "calibration",
                ok,
                f"calibrated on {text} ({calibration.provenance})"
                + (
                    ""
                    if ok
                    else ": no basis for certifying another policy (the suite accepts "
                    f"{', '.join(accepted_provenance)}; gate.accept_calibration opts in)"
                ),
            )
        )

    if baseline_j_hat is not None:
        reference = baseline_j_hat - margin
        value, what = (
            (j_hat, "J_hat") if rule == "point" else (interval.lower, f"lower end of the {interval.kind} interval")
        )
        passed = value >= reference
        criteria.append(
            Criterion(
                "baseline",
                passed,
                f"{what} = {value:.6g} {'>=' if passed else '<'} baseline J_hat {baseline_j_hat:.6g} - margin {margin:g}",
            )
        )
    return Decision(passed=all(c.passed for c in criteria), criteria=tuple(criteria))
