"""The error bounds the gate's intervals are built from: the split of the error budget 1 - c
between zeta_hat and the query margin, order statistics, the Student-t prediction bound and the
query sample's margin (see `evagate.gate.certify`)."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import stdtrit  # Student-t quantiles; scipy.stats would add 0.3 s to every gate's start

ORDER_STATISTIC, STUDENT_T = "order-statistic", "student-t"


# Of the lemma interval's error budget 1 - c, the share given to zeta_hat; the rest bounds the query
# sample's error. zeta_hat is usually the larger term, and its order statistic needs
# ceil(1 / (ZETA_SHARE (1 - c))) - 1 policies to be finite (24 at c = 0.95).
ZETA_SHARE = 0.8


def zeta_level(confidence: float) -> float:
    return 1.0 - ZETA_SHARE * (1.0 - confidence)


def query_level(confidence: float) -> float:
    return 1.0 - (1.0 - ZETA_SHARE) * (1.0 - confidence)


def order_statistic(values: np.ndarray, level: float) -> float:
    """The ceil((n + 1) level)-th smallest of n values: for an exchangeable next value X,
    P(X <= it) >= level. +inf where n is too small for that rank."""
    scores = np.sort(np.asarray(values, dtype=np.float64))
    rank = math.ceil((len(scores) + 1) * level - 1e-9)
    return float(scores[rank - 1]) if 1 <= rank <= len(scores) else math.inf


def min_policies(level: float) -> int:
    """The fewest exchangeable values for which `order_statistic` at `level` is finite."""
    return math.ceil(level / (1.0 - level) - 1e-9)


def order_statistic_zeta(squared_errors: np.ndarray, level: float) -> float:
    """zeta_hat = sqrt of the order-statistic bound on the candidate's zeta^2, clipped at 0."""
    bound = order_statistic(squared_errors, level)
    return math.sqrt(max(bound, 0.0)) if math.isfinite(bound) else math.inf


def student_t_zeta(squared_errors: np.ndarray, level: float) -> float:
    """zeta_hat^2 = a one-sided Student-t prediction bound for the next policy's zeta^2:
    mean + t_{level, n-1} sd sqrt(1 + 1/n). It assumes roughly normal squared errors; on
    right-skewed ones it under-covers (0.92 at n = 40 for exponential errors at 0.95), which is why
    the order statistic decides by default. +inf below two policies."""
    errors = np.asarray(squared_errors, dtype=np.float64)
    n = len(errors)
    if n < 2:
        return math.inf
    spread = errors.std(ddof=1) * math.sqrt(1.0 + 1.0 / n)
    return math.sqrt(max(errors.mean() + stdtrit(n - 1, level) * spread, 0.0))


def query_margin(values: np.ndarray, level: float) -> tuple[float, float]:
    """J_hat averages V_hat over N sampled query states: the sample mean's own error. -> (standard
    error, one-sided Student-t margin at `level`). One query state (a deterministic start, as in the
    gridworld) has no spread to estimate: both are 0."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    if n < 2:
        return 0.0, 0.0
    se = float(values.std(ddof=1) / math.sqrt(n))
    return se, float(stdtrit(n - 1, level) * se)
