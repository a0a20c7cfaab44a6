"""TrainConfig.track_predictor = False (how a reference zoo trains its runs): the predictor, its
assessment rollouts and its pairing are left out of the program, and the policy trains as the same
run with a frozen predictor at beta 0, whose predictor never acts on it."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ROOT
from evagate.bundle import load_bundle
from evagate.errors import InputError
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.config import TrainConfig
from evagate.train.driver import (
    TrainSpec,
    _chunk_runner,
    config_for_suite,
    initial_states,
    predictor_never_started,
    run_training,
)
from evagate.train.eva_a2c import make_train
from evagate.train.parts import make_parts

SUITE = ROOT / "tests" / "assets" / "gridworld_npz.yaml"
UPDATES = 4


def trained(track_predictor: bool):
    ctx = SuiteContext.build(load_suite(SUITE))
    config = config_for_suite(
        ctx, num_envs=16, num_steps=20, beta=0.0, co_learn=False, predictor_layers=1, track_predictor=track_predictor
    )
    frozen = None  # a run without a predictor needs none
    if track_predictor:  # the predictor the run would build, never trained
        frozen = make_parts(config, ctx.deployment, ctx.assessment, ctx.start_states).predictor.init(
            jax.random.PRNGKey(1)
        )
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states, frozen)
    state = fns.init(jax.random.PRNGKey(0))
    update = jax.jit(fns.update)
    rows = []
    for _ in range(UPDATES):
        state, metrics = update(state)
        rows.append(jax.device_get(metrics))
    return jax.device_get(state), rows


@pytest.mark.slow
def test_a_run_without_a_predictor_trains_the_policy_a_frozen_predictor_leaves_alone():
    plain, plain_rows = trained(False)
    frozen, frozen_rows = trained(True)
    leaves = zip(
        jax.tree_util.tree_leaves(plain.policy_params), jax.tree_util.tree_leaves(frozen.policy_params), strict=True
    )
    for a, b in leaves:
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert [r["episodic_return"] for r in plain_rows] == [r["episodic_return"] for r in frozen_rows]
    # Nothing was paired or measured without the predictor; the frozen one was measured throughout.
    assert int(np.asarray(plain.buffer.valid).sum()) == 0 < int(np.asarray(frozen.buffer.valid).sum())
    assert all(np.isnan(r["predictor_mae"]) for r in plain_rows)
    assert all(np.isfinite(r["predictor_mae"]) for r in frozen_rows)


def test_a_run_without_a_predictor_refuses_a_penalty_or_a_fit():
    with pytest.raises(InputError) as refused:
        TrainConfig(beta=0.01, co_learn=False, track_predictor=False)
    assert refused.value.field == "track_predictor"
    with pytest.raises(InputError) as refused:
        TrainConfig(track_predictor=False)  # co-learning by default
    assert refused.value.field == "track_predictor"


def test_the_training_loop_updates_its_state_in_place_with_the_same_result():
    """`run_training`'s update donates the state (no copy of its buffers each update): the state it
    was given is gone, and what it returns is what the same update gives without donation."""
    ctx = SuiteContext.build(load_suite(SUITE))
    config = config_for_suite(ctx, num_envs=16, num_steps=20, beta=0.0, co_learn=False, track_predictor=False)
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    state = initial_states(fns, jax.vmap(jax.random.PRNGKey)(jnp.arange(2)))
    undonated = jax.tree_util.tree_map(jnp.copy, state)
    run = _chunk_runner(fns, {}, config, None, fns.compiler_options)
    in_place, _ = run(state, 0, 2)
    assert all(leaf.is_deleted() for leaf in jax.tree_util.tree_leaves(state))
    update = jax.jit(jax.vmap(fns.update))
    for _ in range(2):
        undonated = update(undonated)[0]
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(in_place), jax.device_get(undonated))


@pytest.mark.slow
def test_a2c_without_predictor_updates_keeps_no_predictor_data_and_ships_the_policy_alone(tmp_path):
    """At beta 0 with no predictor updates nothing reads Xi_A, the pairs or the buffers: the update
    is the program of a run without a predictor (the same work, the same state bit for bit) and its
    bundle is the policy alone, not an unfitted predictor with a calibration."""
    ctx = SuiteContext.build(load_suite(SUITE))
    common = dict(num_envs=16, num_steps=20, beta=0.0, predictor_layers=1, total_timesteps=16 * 20 * 3)
    unused = config_for_suite(ctx, predictor_updates=0, warmup_samples=16, **common)
    plain = config_for_suite(ctx, co_learn=False, track_predictor=False, **common)
    assert not unused.keeps_predictor_data and not plain.keeps_predictor_data

    def run(config):
        fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
        state = fns.init(jax.random.PRNGKey(3))
        update = jax.jit(fns.update)
        cost = update.lower(state).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        for _ in range(UPDATES):
            state, _ = update(state)
        return jax.device_get(state), (cost["flops"], cost["bytes accessed"])

    (unused_state, unused_cost), (plain_state, plain_cost) = run(unused), run(plain)
    assert unused_cost == plain_cost
    jax.tree_util.tree_map(np.testing.assert_array_equal, unused_state, plain_state)

    spec = TrainSpec(config=unused, seed=3)
    [path] = run_training(spec, ctx, tmp_path)
    bundle = load_bundle(path)
    assert bundle.metadata.bundle_kind == "policy" and bundle.predictor is None
    assert bundle.metadata.calibration is None
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3
    assert all(r["buffer_pairs"] == 0 and not r["predictor_active"] and np.isnan(r["predictor_mae"]) for r in rows)
    assert predictor_never_started(tmp_path, spec) == []  # no predictor was to start


def test_only_a_run_that_reads_its_predictor_keeps_its_data():
    assert TrainConfig().keeps_predictor_data  # EvA-RL
    assert TrainConfig(beta=0.0).keeps_predictor_data  # A2C beside a co-learned predictor
    assert TrainConfig(beta=0.01, predictor_updates=0).keeps_predictor_data  # the penalty reads it
    assert TrainConfig(beta=0.0, co_learn=False).keeps_predictor_data  # a frozen predictor's error
    assert not TrainConfig(beta=0.0, predictor_updates=0).keeps_predictor_data
    assert not TrainConfig(beta=0.0, co_learn=False, track_predictor=False).keeps_predictor_data
    with pytest.raises(InputError) as refused:
        TrainConfig(beta=0.0, predictor_updates=0, population_copies=2)  # nothing would fit on the copies
    assert refused.value.field == "population_copies"
