"""predictor.py (Eq. 51-53) and certify.py (bound, range check, gate rules) on hand-worked numbers."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from evagate.certify import ErrorBound, RangeCheck, decide, error_bound, range_check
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


def test_error_bound_is_a_student_t_upper_bound_on_the_mean_squared_error():
    """errors (1, 2, 3): mean 2, sd 1, se 1/sqrt(3), t(0.95, 2) = 2.919986 -> zeta^2 = 3.685854."""
    bound = error_bound(np.array([1.0, 2.0, 3.0]), 0.95, "held-out")
    assert bound.calibration_policies == 3
    np.testing.assert_allclose(bound.zeta**2, 2 + 2.919986 / math.sqrt(3), rtol=1e-6)


def test_error_bound_is_zero_for_exact_fits_and_infinite_for_one_policy():
    assert error_bound(np.zeros(3), 0.95, "in-sample").zeta == 0.0
    assert math.isinf(error_bound(np.array([0.5]), 0.95, "in-sample").zeta)


def test_range_check_scores_distance_outside_the_calibrated_box():
    calibration = np.ones((3, 3))
    assert range_check(np.array([1.0, 1.0, 1.0]), calibration) == RangeCheck(score=0.0, ok=True)
    risky = range_check(np.array([-10.0, 1.0, 1.0]), calibration)
    assert risky.score == pytest.approx(11.0) and not risky.ok
    assert not range_check(np.ones(3), np.empty((0, 3))).ok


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
    decision = decide(j_hat, ErrorBound(zeta, 3, "test"), RangeCheck(0.0, True), rule, threshold)
    assert decision.passed is passed


def test_out_of_range_behaviour_fails_even_when_the_value_passes():
    decision = decide(5.0, ErrorBound(0.0, 3, "test"), RangeCheck(11.0, False), "point", 0.0)
    assert not decision.passed
    assert any("outside the range" in reason for reason in decision.reasons)


def test_query_margin_is_the_student_t_margin_of_the_mean():
    """values (1, 2, 3): sd 1, se 1/sqrt(3), t(0.95, 2) = 2.919986; one value: no spread, no margin."""
    from evagate.certify import query_margin

    se, margin = query_margin(np.array([1.0, 2.0, 3.0]), 0.95)
    np.testing.assert_allclose(se, 1 / math.sqrt(3), rtol=1e-9)
    np.testing.assert_allclose(margin, 2.919986 / math.sqrt(3), rtol=1e-6)
    assert query_margin(np.array([5.0]), 0.95) == (0.0, 0.0)


def test_lower_bound_rule_counts_the_query_margin():
    from evagate.certify import ErrorBound, RangeCheck, decide

    bound, inside = ErrorBound(0.5, 10, "held-out"), RangeCheck(0.0, True)
    assert decide(1.0, bound, inside, "lower-bound", 0.45).passed
    assert not decide(1.0, bound, inside, "lower-bound", 0.45, margin=0.1).passed
