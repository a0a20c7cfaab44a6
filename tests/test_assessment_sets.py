"""The two assessment rollout sets of an update (Xi_A and the penalty's scores) come from one
vmapped rollout: each set is still exactly the rollout its own key gives alone, the two are
independent draws, and a run leaves out the sets nothing reads."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import ROOT
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.driver import config_for_suite
from evagate.train.eva_a2c import assessment_sets
from evagate.train.parts import make_parts
from evagate.train.rollouts import assessment_rollouts

SUITE = ROOT / "tests" / "assets" / "gridworld_npz.yaml"
pytestmark = pytest.mark.slow  # each compiles rollouts and an update's parts


@pytest.fixture(scope="module")
def ctx():
    return SuiteContext.build(load_suite(SUITE))


def _parts(ctx, **overrides):
    config = config_for_suite(ctx, num_envs=8, num_steps=8, predictor_layers=1, **overrides)
    return make_parts(config, ctx.deployment, ctx.assessment, ctx.start_states)


def test_both_sets_are_the_rollouts_their_keys_give_alone(ctx):
    parts = _parts(ctx, beta=0.01)
    params = parts.policy.init(jax.random.PRNGKey(0))
    assess_key, score_key = jax.random.split(jax.random.PRNGKey(5))
    xi, scores = jax.device_get(jax.jit(lambda p: assessment_sets(parts, p, assess_key, score_key))(params))
    alone = [
        jax.device_get(jax.jit(lambda p, k=k: assessment_rollouts(parts, p, k))(params))
        for k in (assess_key, score_key)
    ]
    for got, expected in zip((xi, scores), alone, strict=True):
        assert got.action.shape == (parts.k, parts.config.rollouts_per_state, parts.config.assessment_horizon)
        for field in got._fields:
            np.testing.assert_array_equal(getattr(got, field), getattr(expected, field))
    assert not np.array_equal(xi.action, scores.action)  # independent draws, not one set twice


def test_a_run_draws_only_the_sets_it_reads(ctx):
    key_a, key_b = jax.random.split(jax.random.PRNGKey(1))
    fitted = _parts(ctx, beta=0.0)  # co-learned predictor, no penalty: Xi_A only
    params = fitted.policy.init(jax.random.PRNGKey(0))
    xi, scores = assessment_sets(fitted, params, key_a, key_b)
    assert scores is None
    np.testing.assert_array_equal(xi.action, assessment_rollouts(fitted, params, key_a).action)
    plain = _parts(ctx, beta=0.0, co_learn=False, track_predictor=False)  # plain A2C: neither
    assert plain.config.keeps_predictor_data is False
    assert assessment_sets(plain, params, key_a, key_b) == (None, None)
