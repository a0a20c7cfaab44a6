"""From a predictor's calibration record to an error bound, a range check, and a verdict.

Lemma 3.2: (J - J_hat)^2 <= zeta^2, with zeta^2 the predictor's mean squared value error on the
candidate. zeta is not observable at gate time; it is estimated from per-policy squared errors on
calibration policies, as a one-sided Student-t upper confidence bound on their mean at the
suite's confidence. With fewer than two calibration policies no spread can be estimated and the
bound is infinite: the lower-bound rule then fails rather than trust a single number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

# Assessment returns may differ from the calibrated range by float noise and still be inside it.
RANGE_TOLERANCE = 1e-6


@dataclass(frozen=True)
class ErrorBound:
    zeta: float
    calibration_policies: int
    method: str


@dataclass(frozen=True)
class RangeCheck:
    """score: how far the candidate's assessment returns lie outside the calibrated per-state
    range, in units of that range's width (at least 1). 0 means inside."""

    score: float
    ok: bool


@dataclass(frozen=True)
class Decision:
    passed: bool
    reasons: tuple[str, ...]


def error_bound(squared_errors: np.ndarray, confidence: float, method: str) -> ErrorBound:
    """zeta_hat = sqrt(UCB_confidence(mean of per-policy squared errors)) over n policies."""
    errors = np.asarray(squared_errors, dtype=np.float64)
    n = len(errors)
    if n < 2:
        return ErrorBound(math.inf, n, method)
    spread = errors.std(ddof=1) / math.sqrt(n)
    upper = errors.mean() + stats.t.ppf(confidence, df=n - 1) * spread
    return ErrorBound(math.sqrt(max(upper, 0.0)), n, method)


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
    return se, float(stats.t.ppf(confidence, df=n - 1) * se)


def decide(j_hat: float, bound: ErrorBound, in_range: RangeCheck, rule: str, threshold: float,
           margin: float = 0.0) -> Decision:
    """Gate rules: `point` PASS iff J_hat > threshold (Eq. 57); `lower-bound` PASS iff
    J_hat - zeta_hat - margin >= threshold (`margin`: the query sample's, see `query_margin`).
    Either FAILS when the behaviour is outside the calibrated range, where the bound does not hold."""
    reasons = []
    if rule == "point":
        passed = j_hat > threshold
        reasons.append(f"J_hat = {j_hat:.6g} {'>' if passed else '<='} threshold {threshold:g} (point rule)")
    else:
        lower = j_hat - bound.zeta - margin
        passed = lower >= threshold
        what = "J_hat - zeta - query-sampling margin" if margin > 0 else "J_hat - zeta"
        reasons.append(
            f"lower bound {what} = {lower:.6g} {'>=' if passed else '<'} threshold {threshold:g} (lower-bound rule)"
        )
        if math.isinf(bound.zeta):
            reasons.append(f"zeta cannot be estimated from {bound.calibration_policies} calibration policy(ies)")
    if math.isinf(in_range.score):
        passed = False
        reasons.append("the predictor holds no calibration policies: the error bound does not hold")
    elif not in_range.ok:
        passed = False
        reasons.append(
            f"assessment returns lie outside the range the predictor was calibrated on (score {in_range.score:.3g}): "
            "the error bound does not hold"
        )
    return Decision(passed=passed, reasons=tuple(reasons))
