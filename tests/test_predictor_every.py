"""TrainConfig.predictor_every: the co-learned predictor is fitted on every n-th update only.

On the jittable gridworld with a one-layer predictor and a small warm-up, the predictor's
parameters change in exactly the updates whose index is a multiple of n once the buffer is warm,
and stay bit-for-bit the same in every other update."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import ROOT
from evagate.errors import InputError
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.config import TrainConfig
from evagate.train.driver import config_for_suite
from evagate.train.eva_a2c import make_train

SUITE = ROOT / "tests" / "assets" / "gridworld_npz.yaml"
EVERY, UPDATES = 3, 12


def predictor_changes(every: int) -> tuple[list[bool], list[bool]]:
    """Per update: whether the predictor's parameters changed, and whether its buffer was warm."""
    ctx = SuiteContext.build(load_suite(SUITE))
    config = config_for_suite(
        ctx,
        num_envs=32,
        num_steps=20,
        warmup_samples=32,
        predictor_batch=32,
        buffer_policies=8,
        episodes_per_policy=16,
        predictor_layers=1,
        predictor_every=every,
    )
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    state = fns.init(jax.random.PRNGKey(0))
    update = jax.jit(fns.update)
    changed, warm = [], []
    for _ in range(UPDATES):
        before = jax.device_get(state.predictor_params)
        state, _ = update(state)
        after = jax.device_get(state.predictor_params)
        leaves = zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after), strict=True)
        changed.append(any(not np.array_equal(a, b) for a, b in leaves))
        warm.append(bool(np.asarray(state.buffer.valid).sum() >= config.warmup_samples))
    return changed, warm


@pytest.mark.slow
def test_the_predictor_is_fitted_on_every_nth_update_only():
    changed, warm = predictor_changes(EVERY)
    expected = [warm[u] and u % EVERY == 0 for u in range(UPDATES)]
    assert changed == expected
    assert sum(expected) >= 2  # the warm-up ends early enough for several fits


def test_predictor_every_must_be_positive():
    with pytest.raises(InputError) as refused:
        TrainConfig(predictor_every=0)
    assert refused.value.field == "predictor_every"
