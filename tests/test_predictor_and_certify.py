"""nets/predictor.py (Eq. 51-53) and gate/certify.py (bounds, novelty test, provenance, gate rules) on hand-worked numbers."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from evagate.errors import CheckpointError
from evagate.gate.bounds import (
    min_policies,
    order_statistic,
    order_statistic_zeta,
    query_level,
    query_margin,
    student_t_zeta,
    zeta_level,
)
from evagate.gate.calibration_record import Calibration
from evagate.gate.certify import conformal_interval, decide, lemma_interval
from evagate.gate.novelty import Novelty, behaviour_novelty, novelty_test
from evagate.nets.predictor import LinearPredictor, fit_linear, predicted_values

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


def _entry(value, predicted, squared, returns=(1.0, 1.0, 1.0), **extra):
    return {
        "checkpoint": "p",
        "sha256": "x",
        "assessment_returns": list(returns),
        "value": value,
        "predicted": predicted,
        "squared_error": squared,
        **extra,
    }


def _record(assessment_returns, deployment_returns):
    """A policy record with placeholder observations (calibration entries do not read them)."""
    from evagate.evaluation.records import PolicyRecord

    returns = np.asarray(deployment_returns, np.float64)
    return PolicyRecord(
        checkpoint="p",
        sha256="x",
        assessment_returns=np.asarray(assessment_returns, np.float64),
        fingerprint=None,
        start_obs=np.zeros((len(assessment_returns), 1)),
        query_obs=np.zeros((len(returns), 1)),
        gate_query_obs=np.zeros((0, 1)),
        deployment_returns=returns,
    )


def _calibration(entries, **record):
    return Calibration.from_metadata({"method": "held-out", "policies": entries, **record})


def test_error_budget_is_split_so_the_lemma_interval_holds_at_the_confidence():
    """1 - c = 0.05: 0.04 to zeta_hat, 0.01 to the query margin; the union bound gives 0.95."""
    assert zeta_level(0.95) == pytest.approx(0.96) and query_level(0.95) == pytest.approx(0.99)
    assert (1 - zeta_level(0.95)) + (1 - query_level(0.95)) == pytest.approx(0.05)


def test_order_statistic_zeta_is_the_distribution_free_prediction_bound():
    """n = 24 squared errors 1..24 at level 0.96: rank ceil(25 * 0.96) = 24 -> zeta^2 = 24; n = 23
    is too few (min_policies(0.96) = 24); a negative de-biased bound is clipped to 0 only at the end."""
    errors = np.arange(1.0, 25.0)
    assert min_policies(0.96) == 24 and min_policies(0.95) == 19
    assert order_statistic_zeta(errors, 0.96) == pytest.approx(math.sqrt(24.0))
    assert math.isinf(order_statistic_zeta(errors[:23], 0.96))
    assert order_statistic(errors, 0.5) == 13.0  # ceil(25 * 0.5) = 13
    assert order_statistic_zeta(-np.ones(30), 0.96) == 0.0


def test_student_t_zeta_is_a_prediction_bound_for_the_next_policy():
    """errors (1, 2, 3): mean 2, sd 1, t(0.95, 2) = 2.919986 -> zeta^2 = 2 + 2.919986 sqrt(1 + 1/3)."""
    np.testing.assert_allclose(
        student_t_zeta(np.array([1.0, 2.0, 3.0]), 0.95) ** 2, 2 + 2.919986 * math.sqrt(4 / 3), rtol=1e-6
    )
    assert student_t_zeta(np.zeros(3), 0.95) == 0.0 and math.isinf(student_t_zeta(np.array([0.5]), 0.95))


def test_student_t_zeta_under_covers_right_skewed_errors_where_the_order_statistic_holds():
    """Exponential squared errors, n = 40, nominal 0.95: the t bound covers the next policy's error
    less often than stated; the order statistic at least as often."""
    rng = np.random.default_rng(3)
    draws = rng.exponential(size=(4000, 41))
    t_cover = np.mean([row[40] <= student_t_zeta(row[:40], 0.95) ** 2 for row in draws])
    os_cover = np.mean([row[40] <= order_statistic_zeta(row[:40], 0.95) ** 2 for row in draws])
    assert t_cover < 0.935 and os_cover >= 0.95 - 0.01, (t_cover, os_cover)


def test_query_margin_is_the_student_t_margin_of_the_mean():
    """values (1, 2, 3): sd 1, se 1/sqrt(3), t(0.95, 2) = 2.919986; one value: no spread, no margin."""
    se, margin = query_margin(np.array([1.0, 2.0, 3.0]), 0.95)
    np.testing.assert_allclose(se, 1 / math.sqrt(3), rtol=1e-9)
    np.testing.assert_allclose(margin, 2.919986 / math.sqrt(3), rtol=1e-6)
    assert query_margin(np.array([5.0]), 0.95) == (0.0, 0.0)


def test_conformal_interval_uses_independent_gate_j_hats_or_else_adds_the_query_margin():
    """With gate_j_hat the scores are |J - gate_j_hat|; without, |J - predicted| at level 0.96 plus
    the query margin at 0.99."""
    scores = np.arange(1.0, 25.0)
    independent = _calibration([_entry(0.0, 99.0, 0.0, gate_j_hat=float(x)) for x in scores])
    assert independent.independent_queries
    interval = conformal_interval(2.0, independent, 0.5, np.zeros(4))
    assert (interval.lower, interval.upper, interval.kind) == (-11.0, 15.0, "conformal")  # rank ceil(25 / 2) = 13
    legacy = _calibration([_entry(0.0, float(x), 0.0) for x in scores])
    values = np.array([1.0, 2.0, 3.0])
    half = conformal_interval(0.0, legacy, 0.95, values).half_width
    assert half == pytest.approx(24.0 + query_margin(values, 0.99)[1])


def test_conformal_coverage_holds_with_query_sampling_and_fails_without_it():
    """A stochastic deployment: s_D ~ N(0, 1), V(s) = theta + s, returns g = V(s) + noise; the
    predictor knows the slope and errs on theta by N(0, 0.05^2). The gate's J_hat averages V_hat
    over N = 16 fresh query states, so its error also carries their sampling noise (sd 1/4).
    Scores from independent query draws (what calibrate stores) cover at the stated rate; scores on
    the deployment sample's own states, where that noise cancels, do not."""
    from evagate.evaluation.fit import calibration_entry

    rng = np.random.default_rng(0)
    n_cal, queries, confidence = 39, 16, 0.95

    def policy_measurement():
        theta, offset = rng.normal(), rng.normal(0.0, 0.05)
        states = rng.normal(size=512)
        returns = theta + states[:, None] + rng.normal(0.0, 0.5, size=(512, 2))
        fresh = rng.normal(size=queries)
        record = _record([theta], returns)
        return theta, calibration_entry(record, theta + offset + states, theta + offset + fresh).to_json()

    trials, covered, covered_same_states = 300, [], []
    for _ in range(trials):
        entries = [policy_measurement()[1] for _ in range(n_cal)]
        good = _calibration(entries)
        same_states = _calibration(
            [{k: v for k, v in e.items() if k != "gate_j_hat"} | {"gate_j_hat": e["predicted"]} for e in entries]
        )
        theta, candidate = policy_measurement()
        j_true = theta  # E_s V(s) = theta
        j_hat = candidate["gate_j_hat"]
        covered.append(abs(j_true - j_hat) <= conformal_interval(j_hat, good, confidence, np.zeros(queries)).half_width)
        covered_same_states.append(
            abs(j_true - j_hat) <= conformal_interval(j_hat, same_states, confidence, np.zeros(queries)).half_width
        )
    assert np.mean(covered) >= confidence - 0.03, np.mean(covered)
    assert np.mean(covered_same_states) < 0.8, np.mean(covered_same_states)


def test_debiased_squared_error_removes_the_return_variance():
    """Two states, R = 2: returns (1, 3) and (0, 0), V_hat (2, 1). Per state (mean - V_hat)^2 - S^2 / R:
    (0 - 2/2) and (1 - 0) -> mean 0; the raw error is mean((1-2)^2, (3-2)^2, 1, 1) = 1."""
    from evagate.evaluation.fit import calibration_entry

    entry = calibration_entry(_record([1.0], [[1.0, 3.0], [0.0, 0.0]]), np.array([2.0, 1.0]), np.array([5.0, 7.0]))
    assert entry.debiased_squared_error == pytest.approx(0.0)
    assert entry.squared_error == pytest.approx(1.0)
    assert entry.value == pytest.approx(1.0) and entry.gate_j_hat == pytest.approx(6.0)
    assert entry.rollouts_per_state == 2 and entry.episodes == 4


def test_a_diverged_predictor_cannot_write_a_calibration_entry():
    """A non-finite V_hat is a runtime failure naming the policy, not a record that fails later."""
    from evagate.errors import RuntimeFailure
    from evagate.evaluation.fit import calibration_entry

    with pytest.raises(RuntimeFailure, match="not finite") as error:
        calibration_entry(_record([1.0], [[1.0], [0.0]]), np.array([2.0, np.nan]))
    assert "p" in error.value.one_line()


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"value": float("inf")}, "value"),
        ({"assessment_returns": [1.0, float("-inf"), 1.0]}, "assessment_returns"),
        ({"squared_error": -0.5}, "squared_error"),
        ({"value": "1.0"}, "value"),
    ],
)
def test_calibration_entries_are_validated(bad, field):
    entry = _entry(1.0, 1.0, 0.1) | bad
    with pytest.raises(CheckpointError) as info:
        Calibration.from_metadata({"policies": [_entry(1.0, 1.0, 0.1), entry]}, "pred.ckpt")
    assert info.value.field.startswith(f"metadata.calibration.policies.1.{field}")


def test_calibration_entries_of_different_lengths_are_refused():
    with pytest.raises(CheckpointError, match="different lengths"):
        Calibration.from_metadata({"policies": [_entry(1.0, 1.0, 0.1), _entry(1.0, 1.0, 0.1, returns=(1.0,))]})


@pytest.mark.parametrize(
    "record, provenance",
    [
        ({"method": "in-sample"}, "in-sample"),
        ({"method": "held-out"}, "held-out"),  # entries with bundle hashes: evagate calibrate's
        ({"method": "held-out", "provenance": "zoo"}, "zoo"),
    ],
)
def test_provenance_is_stated_or_inferred(record, provenance):
    assert _calibration([_entry(1.0, 1.0, 0.1)], **record).provenance == provenance
    in_run = Calibration.from_metadata({"method": "held-out", "policies": [_entry(1.0, 1.0, 0.1) | {"sha256": ""}]})
    assert in_run.provenance == "in-run"  # training's snapshots have no bundle hash


def test_novelty_scores_are_nearest_neighbour_distances_in_scaled_features():
    """Calibration (0), (0), (1), candidate (3): feature std over the four is 1.2247; nearest
    neighbours 0, 0, 1, 2 in raw units. The candidate is the most novel of 4: p = 1/4."""
    result = novelty_test(np.array([3.0]), np.array([[0.0], [0.0], [1.0]]), (slice(0, 1),), 0.05, "returns")
    scale = np.std([0.0, 0.0, 1.0, 3.0])
    assert result.score == pytest.approx(2.0 / scale)
    assert result.p_value == pytest.approx(0.25)
    assert result.level == pytest.approx(0.25) and not result.ok  # 3 policies allow no p below 1/4
    inside = novelty_test(np.array([0.0]), np.array([[0.0], [0.0], [1.0]]), (slice(0, 1),), 0.05, "returns")
    assert inside.ok and inside.p_value == pytest.approx(1.0)  # ties (three 0s) count as at least as novel


def test_novelty_test_refuses_exchangeable_candidates_at_its_level():
    """Candidates drawn from the calibration policies' own law are refused at rate <= level (here
    exactly floor(0.05 * 40) / 40 = 0.05 for continuous features)."""
    rng = np.random.default_rng(1)
    n, trials, level = 39, 3000, 0.05
    refused = [
        not novelty_test(row[-1], row[:-1], (slice(0, 3), slice(3, 6)), level, "f").ok
        for row in rng.normal(size=(trials, n + 1, 6))
    ]
    assert level - 0.015 <= np.mean(refused) <= level + 0.015, np.mean(refused)


def test_fingerprint_exposes_a_policy_whose_returns_look_like_the_calibration_policies():
    """Returns identical to every calibration policy's, but a uniform action distribution where
    they all act nearly deterministically: refused on the fingerprint. A kind that exposes no
    action distribution cannot drop that half of the test: refused too."""
    rng = np.random.default_rng(2)
    probs = np.full((30, 2, 3), 0.02) + np.eye(3)[rng.integers(0, 3, size=(30, 2))] * 0.94
    calibration = Calibration.from_metadata(
        {
            "method": "held-out",
            "policies": [_entry(1.0, 1.0, 0.1, returns=(1.0, 0.0), fingerprint=p.tolist()) for p in probs],
        }
    )
    uniform = np.full((2, 3), 1 / 3)
    assert not behaviour_novelty(np.array([1.0, 0.0]), uniform, calibration, 0.05).ok
    blind = behaviour_novelty(np.array([1.0, 0.0]), None, calibration, 0.05)
    assert not blind.ok and blind.p_value == 0.0 and "no action fingerprint" in blind.features, blind
    assert behaviour_novelty(np.array([1.0, 0.0]), probs[0], calibration, 0.05).ok
    returns_only = Calibration.from_metadata(
        {"method": "held-out", "policies": [_entry(1.0, 1.0, 0.1, returns=(1.0, 0.0)) for _ in probs]}
    )
    assert behaviour_novelty(np.array([1.0, 0.0]), None, returns_only, 0.05).ok  # returns against returns


def test_a_fingerprint_of_another_shape_is_refused_not_left_out():
    """A candidate whose action distribution has another width than the calibration policies' (a
    phantom fourth action where they have three) cannot be compared on it: refused, where comparing
    its returns alone would pass it and switch the fingerprint half of the test off."""
    rng = np.random.default_rng(3)
    probs = np.full((30, 2, 3), 0.02) + np.eye(3)[rng.integers(0, 3, size=(30, 2))] * 0.94
    calibration = Calibration.from_metadata(
        {
            "method": "held-out",
            "policies": [_entry(1.0, 1.0, 0.1, returns=(1.0, 0.0), fingerprint=p.tolist()) for p in probs],
        }
    )
    phantom = np.concatenate([probs[0], np.zeros((2, 1))], axis=1)  # the same choices, and a fourth action
    novelty = behaviour_novelty(np.array([1.0, 0.0]), phantom, calibration, 0.05)
    assert not novelty.ok and novelty.p_value == 0.0 and "another shape" in novelty.features, novelty
    assert novelty.policies == 30


def _decide(
    j_hat, half_width, rule, threshold, novelty=Novelty(0.0, 1.0, 0.05, True, "returns", 30), provenance="zoo", **kwargs
):
    calibration = _calibration([_entry(1.0, 1.0, 0.1)] * 30, provenance=provenance)
    return decide(j_hat, lemma_interval(j_hat, half_width, 0.0), novelty, rule, threshold, calibration, 0.95, **kwargs)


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
    expected = ["threshold", "in-distribution"] + (["calibration"] if rule == "lower-bound" else [])
    assert [c.name for c in decision.criteria] == expected
    assert decision.criteria[0].passed is passed


def test_novel_behaviour_fails_even_when_the_value_passes():
    decision = _decide(5.0, 0.0, "point", 0.0, novelty=Novelty(9.0, 0.02, 0.05, False, "returns", 49))
    assert not decision.passed
    threshold, in_distribution = decision.criteria
    assert threshold.passed and not in_distribution.passed
    assert "unlike every calibration policy" in in_distribution.message and "p = 0.02" in in_distribution.message


@pytest.mark.parametrize(
    "provenance, accepted, passed",
    [
        ("zoo", ("zoo", "held-out"), True),
        ("held-out", ("zoo", "held-out"), True),
        ("in-run", ("zoo", "held-out"), False),
        ("in-run", ("zoo", "in-run"), True),
        ("in-sample", ("zoo", "held-out"), False),
        ("in-sample", ("in-sample",), True),
    ],
)
def test_each_provenance_rule_flips_the_lower_bound_verdict(provenance, accepted, passed):
    decision = _decide(1.0, 0.1, "lower-bound", 0.0, provenance=provenance, accepted_provenance=accepted)
    assert decision.passed is passed
    calibration = [c for c in decision.criteria if c.name == "calibration"][0]
    assert calibration.passed is passed and f"({provenance})" in calibration.message
    assert _decide(1.0, 0.1, "point", 0.0, provenance=provenance, accepted_provenance=accepted).passed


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


def test_unbounded_intervals_say_how_many_policies_they_need():
    calibration = _calibration([_entry(1.0, 1.0, 0.1, gate_j_hat=1.0)] * 16)
    conformal = conformal_interval(1.0, calibration, 0.95, np.zeros(1))
    decision = decide(
        1.0, conformal, Novelty(0.0, 1.0, 0.05, True, "returns", 16), "lower-bound", 0.0, calibration, 0.95
    )
    assert not decision.passed and "needs at least 19 calibration policies" in decision.criteria[0].message
    lemma = lemma_interval(1.0, math.inf, 0.0)
    decision = decide(1.0, lemma, Novelty(0.0, 1.0, 0.05, True, "returns", 16), "lower-bound", 0.0, calibration, 0.95)
    assert "needs at least 24 calibration policies" in decision.criteria[0].message


def test_lower_bound_rule_counts_the_query_margin():
    def passes(margin):
        return _decide_margin(margin).passed

    def _decide_margin(margin):
        calibration = _calibration([_entry(1.0, 1.0, 0.1)] * 30)
        return decide(
            1.0,
            lemma_interval(1.0, 0.5, margin),
            Novelty(0.0, 1.0, 0.05, True, "r", 30),
            "lower-bound",
            0.45,
            calibration,
            0.95,
        )

    assert passes(0.0) and not passes(0.1)


def test_neighbours_predictor_averages_the_nearest_fitted_values():
    """Fitted returns (0), (1), (10) with J 0, 1, 10; 2 neighbours: a candidate at 0.9 is nearest to
    1 and 0 -> 0.5; at 8 nearest to 10 and 1 -> 5.5 (standardized by the fitted spread, which
    keeps the order of distances)."""
    from evagate.evaluation.fit import neighbour_params
    from evagate.nets.predictor import NeighboursPredictor

    predictor = NeighboursPredictor(num_states=1, neighbours=2)
    params = neighbour_params(np.array([[0.0], [1.0], [10.0]]), np.array([0.0, 1.0, 10.0]))
    value = lambda r: float(predictor.value(params, None, jnp.asarray([r]), jnp.zeros(1)))
    assert value(0.9) == pytest.approx(0.5) and value(8.0) == pytest.approx(5.5)


def test_fingerprint_summary_ignores_which_action_is_which():
    """Per state entropy, max and min probability, then the largest mean action probability and the
    mean entropy: a deterministic and a uniform state over 2 actions."""
    from evagate.nets.predictor import fingerprint_summary

    probs = jnp.asarray([[1.0, 0.0], [0.5, 0.5]])
    summary = np.asarray(fingerprint_summary(probs))
    np.testing.assert_allclose(summary, [0.0, np.log(2), 1.0, 0.5, 0.0, 0.5, 0.75, np.log(2) / 2], atol=1e-6)
    swapped = np.asarray(fingerprint_summary(probs[:, ::-1]))
    np.testing.assert_allclose(swapped, summary, atol=1e-6)


def test_greedy_design_picks_the_informative_state_first():
    """Pool of 4 states; only state 2's returns carry the policies' values: it is chosen, and the
    cross-validated error falls below that of predicting without it."""
    from evagate.population.design import cv_rmse, greedy_states

    rng = np.random.default_rng(0)
    values = rng.uniform(0, 10, size=40)
    returns = rng.normal(size=(40, 4))
    returns[:, 2] = values + rng.normal(0, 0.1, size=40)
    labels = np.arange(40) % 5
    states, rmse = greedy_states(returns, None, 2, lambda features: cv_rmse(features, values, labels))
    assert states[0] == 2 and rmse < 0.5 * cv_rmse(returns[:, [0]], values, labels)


def test_probability_summary_matches_the_predictors_fingerprint_summary():
    from evagate.gate.novelty import probability_summary
    from evagate.nets.predictor import fingerprint_summary

    probs = np.random.default_rng(0).dirichlet(np.ones(4), size=(3, 5))
    np.testing.assert_allclose(
        probability_summary(probs),
        np.stack([np.asarray(fingerprint_summary(jnp.asarray(p))) for p in probs]),
        atol=1e-5,
    )


def test_gaussian_fingerprints_summarise_action_size_and_spread():
    """[k, 2A] means and stds: per state the RMS mean and mean log std, then their means; the numpy
    twin agrees, and a neighbours predictor on Gaussian fingerprints uses it."""
    from evagate.gate.novelty import moments_summary as numpy_summary
    from evagate.nets.predictor import NeighboursPredictor, fingerprint_summary

    moments = jnp.asarray([[3.0, 4.0, 1.0, 1.0], [0.0, 0.0, 2.0, 0.5]])  # state 1: mean (3, 4); state 2: mean 0
    expected = [np.sqrt(12.5), 0.0, 0.0, 0.0, np.sqrt(12.5) / 2, 0.0]  # log 2 + log 0.5 = 0
    np.testing.assert_allclose(np.asarray(fingerprint_summary(moments, "moments")), expected, atol=1e-6)
    np.testing.assert_allclose(numpy_summary(np.asarray(moments)[None])[0], expected, atol=1e-6)
    predictor = NeighboursPredictor(num_states=2, fingerprint_size=8, fingerprint_kind="moments")
    np.testing.assert_allclose(
        np.asarray(predictor.features(jnp.asarray([1.0, 2.0]), moments))[2:], expected, atol=1e-6
    )
    assert "fingerprint_kind" not in NeighboursPredictor(num_states=2, fingerprint_size=8).config()  # old hashes hold
    with pytest.raises(TypeError):
        NeighboursPredictor(num_states=2, fingerprint_kind="raw")
