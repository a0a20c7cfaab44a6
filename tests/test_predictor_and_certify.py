"""predictor.py (Eq. 51-53) and certify.py (bound, range check, gate rules) on hand-worked numbers."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from evagate.certify import (
    ErrorBound,
    RangeCheck,
    conformal_half_width,
    conformal_interval,
    decide,
    error_bound,
    lemma_interval,
    min_conformal_policies,
    range_check,
)
from evagate.predictor import LinearPredictor, fit_linear, predicted_values

SAFE_RETURNS = jnp.ones((3, 3))
SAFE_VALUES = jnp.ones(3)


def test_minimum_norm_fit_without_intercept_gives_thirds():
    """Eq. 53: three policies with returns (1, 1, 1) and J = 1 -> b = 0, w = (1/3, 1/3, 1/3)."""
    params = fit_linear(SAFE_RETURNS, SAFE_VALUES)
    np.testing.assert_allclose(params["w"], [1 / 3] * 3, atol=1e-6)
    assert float(params["b"]) == 0.0


def test_minimum_norm_fit_with_intercept_spreads_over_b_too():
    """With b as a fourth unknown, the minimum-norm solution of b + w1 + w2 + w3 = 1 is all 1/4."""
    params = fit_linear(SAFE_RETURNS, SAFE_VALUES, intercept=True)
    np.testing.assert_allclose(params["w"], [0.25] * 3, atol=1e-6)
    np.testing.assert_allclose(params["b"], 0.25, atol=1e-6)


def test_linear_prediction_of_eq_55_and_56():
    predictor = LinearPredictor(num_states=3)
    params = fit_linear(SAFE_RETURNS, SAFE_VALUES)
    queries = jnp.zeros((4, 3))
    safe = predicted_values(predictor, params, jnp.zeros((3, 3)), jnp.array([1.0, 1.0, 1.0]), queries)
    risky = predicted_values(predictor, params, jnp.zeros((3, 3)), jnp.array([-10.0, 1.0, 1.0]), queries)
    np.testing.assert_allclose(safe, [1.0] * 4, atol=1e-6)
    np.testing.assert_allclose(risky, [-8 / 3] * 4, atol=1e-6)


def test_error_bound_is_a_student_t_prediction_bound_for_the_next_policy():
    """errors (1, 2, 3): mean 2, sd 1, t(0.95, 2) = 2.919986 -> zeta^2 = 2 + 2.919986 * sqrt(1 + 1/3)."""
    bound = error_bound(np.array([1.0, 2.0, 3.0]), 0.95, "held-out")
    assert bound.calibration_policies == 3
    np.testing.assert_allclose(bound.zeta**2, 2 + 2.919986 * math.sqrt(4 / 3), rtol=1e-6)


def test_error_bound_is_zero_for_exact_fits_and_infinite_for_one_policy():
    assert error_bound(np.zeros(3), 0.95, "in-sample").zeta == 0.0
    assert math.isinf(error_bound(np.array([0.5]), 0.95, "in-sample").zeta)


def test_range_check_scores_distance_outside_the_calibrated_box():
    calibration = np.ones((3, 3))
    assert range_check(np.array([1.0, 1.0, 1.0]), calibration) == RangeCheck(score=0.0, ok=True)
    risky = range_check(np.array([-10.0, 1.0, 1.0]), calibration)
    assert risky.score == pytest.approx(11.0) and not risky.ok
    assert not range_check(np.ones(3), np.empty((0, 3))).ok


def _decide(j_hat, half_width, rule, threshold, in_range=RangeCheck(0.0, True), **kwargs):
    interval = lemma_interval(j_hat, ErrorBound(half_width, 3, "test"), 0.0)
    return decide(j_hat, interval, in_range, rule, threshold, calibration_policies=3, confidence=0.95, **kwargs)


@pytest.mark.parametrize(
    "rule, j_hat, zeta, threshold, passed",
    [
        ("point", 1.0, 0.0, 0.0, True),
        ("point", 1.0, 0.0, 1.0, False),  # Eq. 57 is strict
        ("point", 1.0, 5.0, 0.0, True),  # the point rule ignores zeta
        ("lower-bound", 1.0, 0.5, 0.5, True),
        ("lower-bound", 1.0, 0.5, 0.6, False),
        ("lower-bound", 1.0, math.inf, -100.0, False),
    ],
)
def test_gate_rules_flip_at_the_threshold(rule, j_hat, zeta, threshold, passed):
    decision = _decide(j_hat, zeta, rule, threshold)
    assert decision.passed is passed
    assert [c.name for c in decision.criteria] == ["threshold", "in-distribution"]
    assert decision.criteria[0].passed is passed


def test_out_of_range_behaviour_fails_even_when_the_value_passes():
    decision = _decide(5.0, 0.0, "point", 0.0, in_range=RangeCheck(11.0, False))
    assert not decision.passed
    threshold, in_distribution = decision.criteria
    assert threshold.passed and not in_distribution.passed
    assert "outside the range" in in_distribution.message


@pytest.mark.parametrize("rule", ["point", "lower-bound"])
def test_baseline_criterion_flips_at_baseline_minus_margin(rule):
    """lower-bound: the candidate's lower end (1.0 - 0.5) against baseline J_hat - margin;
    point: J_hat 1.0 against it."""
    value = 0.5 if rule == "lower-bound" else 1.0
    at = dict(baseline_j_hat=value + 0.2, margin=0.2)  # reference = value: passes (>=)
    above = dict(baseline_j_hat=value + 0.2, margin=0.19)  # reference just above value: fails
    assert _decide(1.0, 0.5, rule, -10.0, **at).passed
    failing = _decide(1.0, 0.5, rule, -10.0, **above)
    assert not failing.passed and [c.name for c in failing.criteria if not c.passed] == ["baseline"]


def test_conformal_half_width_is_the_finite_sample_order_statistic():
    """n = 19 scores 1..19 at 0.95: rank ceil(20 * 0.95) = 19, the largest; n = 18 cannot support 0.95."""
    scores = np.arange(1.0, 20.0)
    assert min_conformal_policies(0.95) == 19 and min_conformal_policies(0.9) == 9
    assert conformal_half_width(scores, 0.95) == 19.0
    assert conformal_half_width(scores, 0.5) == 10.0  # ceil(20 * 0.5) = 10
    assert math.isinf(conformal_half_width(scores[:18], 0.95))
    interval = conformal_interval(2.0, scores, 0.5)
    assert (interval.lower, interval.upper, interval.kind) == (-8.0, 12.0, "conformal")


def test_conformal_interval_covers_exchangeable_errors_at_the_stated_rate():
    """Calibration and candidate errors drawn from one heavy-tailed law: coverage >= 0.9 over many trials,
    and not far above it (the finite-sample guarantee is at most 1/(n+1) above)."""
    rng = np.random.default_rng(0)
    n, trials, confidence = 29, 4000, 0.9
    errors = rng.standard_t(df=2, size=(trials, n + 1))
    half = np.array([conformal_half_width(np.abs(row[:n]), confidence) for row in errors])
    covered = np.abs(errors[:, n]) <= half
    assert confidence - 0.015 <= covered.mean() <= confidence + 1 / (n + 1) + 0.015


def test_unbounded_conformal_interval_says_how_many_policies_it_needs():
    interval = conformal_interval(1.0, np.ones(16), 0.95)
    decision = decide(1.0, interval, RangeCheck(0.0, True), "lower-bound", 0.0, calibration_policies=16,
                      confidence=0.95)
    assert not decision.passed and "needs at least 19 calibration policies" in decision.criteria[0].message


def test_query_margin_is_the_student_t_margin_of_the_mean():
    """values (1, 2, 3): sd 1, se 1/sqrt(3), t(0.95, 2) = 2.919986; one value: no spread, no margin."""
    from evagate.certify import query_margin

    se, margin = query_margin(np.array([1.0, 2.0, 3.0]), 0.95)
    np.testing.assert_allclose(se, 1 / math.sqrt(3), rtol=1e-9)
    np.testing.assert_allclose(margin, 2.919986 / math.sqrt(3), rtol=1e-6)
    assert query_margin(np.array([5.0]), 0.95) == (0.0, 0.0)


def test_lower_bound_rule_counts_the_query_margin():
    bound, inside = ErrorBound(0.5, 10, "held-out"), RangeCheck(0.0, True)

    def passes(margin):
        return decide(1.0, lemma_interval(1.0, bound, margin), inside, "lower-bound", 0.45, 10, 0.95).passed

    assert passes(0.0) and not passes(0.1)
