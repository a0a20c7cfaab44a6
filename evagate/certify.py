"""From a predictor's calibration record to intervals, a range check, and a verdict.

Lemma 3.2: (J - J_hat)^2 <= zeta^2, with zeta^2 the predictor's mean squared value error on the
candidate. zeta is not observable at gate time; it is bounded from per-policy squared errors on
calibration policies, by a one-sided Student-t prediction bound for the candidate's zeta^2 at the
suite's confidence (see `error_bound`). With fewer than two calibration policies no spread can be estimated and the
bound is infinite: the lower-bound rule then fails rather than trust a single number.

The split-conformal interval uses the calibration policies' absolute errors |J - J_hat| instead:
its half-width is their ceil((n + 1) c)-th smallest value, which covers a candidate exchangeable
with the calibration policies with probability >= c whatever the error distribution; with fewer
than c / (1 - c) policies (19 at c = 0.95) no such order statistic exists and the interval is
unbounded.

Both measure the error with Monte Carlo targets: a calibration policy's squared error includes the
variance of its deployment returns and its |J - J_hat| the noise of its Monte Carlo J. Both only
widen the intervals (conservative), never narrow them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import stdtrit  # Student-t quantiles; scipy.stats would add 0.3 s to every gate's start

# Assessment returns may differ from the calibrated range by float noise and still be inside it.
RANGE_TOLERANCE = 1e-6
LEMMA, CONFORMAL = "lemma-3.2", "conformal"


@dataclass(frozen=True)
class Calibration:
    """Calibration policies: squared errors `[n]`, absolute errors |J - J_hat| `[n]`, assessment
    returns `[n, k]`, and how they were obtained."""

    squared_errors: np.ndarray
    abs_errors: np.ndarray
    assessment_returns: np.ndarray
    method: str
    note: str

    @classmethod
    def from_metadata(cls, calibration: dict[str, Any] | None) -> "Calibration":
        calibration = calibration or {}
        entries = calibration.get("policies", [])
        squared = np.asarray([entry["squared_error"] for entry in entries], dtype=np.float64)
        absolute = np.asarray([abs(entry["value"] - entry["predicted"]) for entry in entries], dtype=np.float64)
        returns = np.asarray([entry["assessment_returns"] for entry in entries], dtype=np.float64)
        return cls(squared, absolute, returns.reshape(len(entries), -1), calibration.get("method", "none"),
                   calibration.get("note", ""))

    @property
    def policies(self) -> int:
        return len(self.squared_errors)

    def half_widths(self, confidence: float) -> dict[str, float]:
        """The half-width of each interval this record supports, before the query margin: zeta_hat
        for Lemma 3.2, the conformal quantile for the conformal interval."""
        return {LEMMA: error_bound(self.squared_errors, confidence, self.method).zeta,
                CONFORMAL: conformal_half_width(self.abs_errors, confidence)}


@dataclass(frozen=True)
class ErrorBound:
    zeta: float
    calibration_policies: int
    method: str


@dataclass(frozen=True)
class Interval:
    kind: str  # LEMMA or CONFORMAL
    half_width: float  # +inf when the calibration set cannot support it
    lower: float
    upper: float


@dataclass(frozen=True)
class RangeCheck:
    """score: how far the candidate's assessment returns lie outside the calibrated per-state
    range, in units of that range's width (at least 1). 0 means inside."""

    score: float
    ok: bool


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
        return tuple(criterion.message for criterion in self.criteria)


def error_bound(squared_errors: np.ndarray, confidence: float, method: str) -> ErrorBound:
    """zeta_hat^2 = a one-sided Student-t *prediction* bound for the next policy's zeta^2 from n
    calibration policies' squared errors: mean + t_{c, n-1} * sd * sqrt(1 + 1/n).

    Not a confidence bound on their mean: that one bounds the average policy's error and, on a
    held-out family of gridworld policies (tests/test_certification.py), covered only 85% of
    candidates at 95%. Lemma 3.2 holds per policy (|J - J_hat| <= zeta), so a bound on the
    candidate's own zeta is what makes the interval cover it. The t bound assumes roughly normal
    squared errors; the conformal interval needs no such assumption."""
    errors = np.asarray(squared_errors, dtype=np.float64)
    n = len(errors)
    if n < 2:
        return ErrorBound(math.inf, n, method)
    spread = errors.std(ddof=1) * math.sqrt(1.0 + 1.0 / n)
    upper = errors.mean() + stdtrit(n - 1, confidence) * spread
    return ErrorBound(math.sqrt(max(upper, 0.0)), n, method)


def min_conformal_policies(confidence: float) -> int:
    """The fewest calibration policies for which a split-conformal interval at `confidence` is finite."""
    return math.ceil(confidence / (1.0 - confidence) - 1e-9)


def conformal_half_width(abs_errors: np.ndarray, confidence: float) -> float:
    """The ceil((n + 1) * confidence)-th smallest of n calibration scores |J - J_hat|; +inf if n is too small."""
    scores = np.sort(np.asarray(abs_errors, dtype=np.float64))
    rank = math.ceil((len(scores) + 1) * confidence - 1e-9)
    return float(scores[rank - 1]) if rank <= len(scores) else math.inf


def lemma_interval(j_hat: float, bound: ErrorBound, query_margin: float) -> Interval:
    """J_hat ± (zeta_hat + the query sample's margin)."""
    half = bound.zeta + query_margin
    return Interval(LEMMA, half, j_hat - half, j_hat + half)


def conformal_interval(j_hat: float, abs_errors: np.ndarray, confidence: float) -> Interval:
    """J_hat ± the split-conformal quantile. The calibration scores were measured with the same
    query-sampling noise in J_hat, so no extra margin is added."""
    half = conformal_half_width(abs_errors, confidence)
    return Interval(CONFORMAL, half, j_hat - half, j_hat + half)


def range_check(candidate_returns: np.ndarray, calibration_returns: np.ndarray) -> RangeCheck:
    """candidate `[k]` against the calibration policies' `[n, k]` assessment returns."""
    if len(calibration_returns) == 0:
        return RangeCheck(score=math.inf, ok=False)  # nothing calibrated: no range holds
    low, high = calibration_returns.min(axis=0), calibration_returns.max(axis=0)
    width = np.maximum(high - low, 1.0)
    outside = np.maximum(low - candidate_returns, 0.0) + np.maximum(candidate_returns - high, 0.0)
    score = float((outside / width).max())
    return RangeCheck(score=score, ok=score <= RANGE_TOLERANCE)


def query_margin(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """J_hat averages V_hat over N sampled query states s_D ~ mu_D, while Lemma 3.2 bounds
    |J - E_mu V_hat|: the sample mean's own error is added to the interval. -> (standard error,
    one-sided Student-t margin at `confidence`). One query state (a deterministic start, as in
    the gridworld) has no spread to estimate: both are 0."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    if n < 2:
        return 0.0, 0.0
    se = float(values.std(ddof=1) / math.sqrt(n))
    return se, float(stdtrit(n - 1, confidence) * se)


def _unbounded_reason(interval: Interval, calibration_policies: int, confidence: float) -> str:
    if interval.kind == CONFORMAL:
        return (f"a conformal interval at confidence {confidence:g} needs at least "
                f"{min_conformal_policies(confidence)} calibration policies; the predictor has {calibration_policies}")
    return f"zeta cannot be estimated from {calibration_policies} calibration policy(ies)"


def decide(j_hat: float, interval: Interval, in_range: RangeCheck, rule: str, threshold: float,
           calibration_policies: int, confidence: float,
           baseline_j_hat: float | None = None, margin: float = 0.0) -> Decision:
    """The gate's criteria; it PASSES iff all of them pass.

    - threshold: `point` PASS iff J_hat > threshold (Eq. 57); `lower-bound` PASS iff the chosen
      interval's lower end >= threshold.
    - in-distribution: the assessment returns lie inside the calibrated range, where the bound holds.
    - baseline (when a baseline's J_hat is given): not worse than it by more than `margin`. Under
      `lower-bound` the candidate's lower end is held against the baseline's J_hat (the candidate
      carries the burden of proof); under `point`, J_hat against J_hat."""
    criteria = []
    if rule == "point":
        passed = j_hat > threshold
        criteria.append(Criterion("threshold", passed,
                                  f"J_hat = {j_hat:.6g} {'>' if passed else '<='} threshold {threshold:g} (point rule)"))
    else:
        passed = interval.lower >= threshold
        message = (f"lower end of the {interval.kind} interval = {interval.lower:.6g} "
                   f"{'>=' if passed else '<'} threshold {threshold:g} (lower-bound rule)")
        if math.isinf(interval.half_width):
            message += "; " + _unbounded_reason(interval, calibration_policies, confidence)
        criteria.append(Criterion("threshold", passed, message))

    if math.isinf(in_range.score):
        criteria.append(Criterion("in-distribution", False,
                                  "the predictor holds no calibration policies: the error bound does not hold"))
    elif not in_range.ok:
        criteria.append(Criterion(
            "in-distribution", False,
            f"assessment returns lie outside the range the predictor was calibrated on (score {in_range.score:.3g}): "
            "the error bound does not hold"))
    else:
        criteria.append(Criterion("in-distribution", True,
                                  "assessment returns lie inside the range the predictor was calibrated on"))

    if baseline_j_hat is not None:
        reference = baseline_j_hat - margin
        value, what = (j_hat, "J_hat") if rule == "point" else (interval.lower, f"lower end of the {interval.kind} interval")
        passed = value >= reference
        criteria.append(Criterion(
            "baseline", passed,
            f"{what} = {value:.6g} {'>=' if passed else '<'} baseline J_hat {baseline_j_hat:.6g} - margin {margin:g}"))
    return Decision(passed=all(c.passed for c in criteria), criteria=tuple(criteria))
