"""Assessment design's scores: a greedy search over noisy assessment returns finds states whose
noise tracks J on the draw it searched, so the error the design reports comes from a second,
independent draw. Here the true errors are known in closed form."""

from __future__ import annotations

import numpy as np

from evagate.population.design import linear_cv_rmse, select_and_check

MEMBERS, POOL, STATES = 60, 40, 8


def _population(seed: int):
    rng = np.random.default_rng(seed)
    groups = [f"run{i // 5}" for i in range(MEMBERS)]  # 12 training runs of 5 members
    values = rng.normal(size=MEMBERS)
    return rng, groups, values


def test_returns_that_are_only_noise_score_as_no_assessment_on_the_second_draw():
    rng, groups, values = _population(0)
    first, second = rng.normal(size=(MEMBERS, POOL)), rng.normal(size=(MEMBERS, POOL))
    score = lambda features: linear_cv_rmse(features, values, groups)  # noqa: E731
    baseline = linear_cv_rmse(np.zeros((MEMBERS, 1)), values, groups)
    states, search, checked = select_and_check(first, second, None, STATES, score)
    assert search < 0.92 * baseline, (search, baseline)  # the search's own draw flatters noise
    assert checked > 0.95 * baseline, (checked, baseline)  # a fresh draw shows it carries nothing


def test_each_state_an_unbiased_noisy_reading_of_j_scores_near_sigma_over_root_k():
    """Every pool state returns J + N(0, 1): the best linear J_hat from k states is their mean, whose
    error is 1 / sqrt(k); the search's own draw claims much less."""
    rng, groups, values = _population(0)
    first = values[:, None] + rng.normal(size=(MEMBERS, POOL))
    second = values[:, None] + rng.normal(size=(MEMBERS, POOL))
    score = lambda features: linear_cv_rmse(features, values, groups)  # noqa: E731
    states, search, checked = select_and_check(first, second, None, STATES, score)
    floor = 1.0 / np.sqrt(len(states))
    assert search < 0.75 * floor, (search, floor, len(states))
    assert 0.85 * floor < checked < 1.3 * floor, (checked, floor, len(states))
