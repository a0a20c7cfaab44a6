"""The XLA options `evagate train` compiles an update with (`update_compiler_options`): single-
threaded Eigen in place of YNNPACK for the predictor's tiny products, on CPU, wherever the update
fits the predictor or differentiates it; XLA's defaults everywhere else. Compiled with them, an
EvA-RL run on the jittable gridworld computes what the default compile computes, to float32
rounding."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import ROOT
from evagate.bundle import load_bundle
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.config import TrainConfig, TrainSpec
from evagate.train.driver import config_for_suite, run_training
from evagate.train.eva_a2c import make_train, update_compiler_options

PREDICTOR_OPTIONS = {"xla_cpu_multi_thread_eigen": False, "xla_cpu_experimental_ynn_fusion_type": ""}


def test_the_predictor_options_apply_where_the_update_runs_the_predictor():
    cpu = lambda **fields: update_compiler_options(TrainConfig(**fields), "cpu")  # noqa: E731
    assert cpu(beta=0.01) == PREDICTOR_OPTIONS  # EvA-RL: the fit and the penalty
    assert cpu(beta=0.0) == PREDICTOR_OPTIONS  # A2C beside a co-learned predictor: the fit
    assert cpu(beta=0.01, co_learn=False) == PREDICTOR_OPTIONS  # a frozen predictor: the penalty
    assert cpu(beta=0.0, predictor_updates=0) == {}  # A2C: no predictor data kept
    assert cpu(beta=0.0, co_learn=False) == {}  # a frozen predictor, only evaluated
    assert cpu(beta=0.0, co_learn=False, track_predictor=False) == {}  # plain A2C
    assert update_compiler_options(TrainConfig(beta=0.01), "gpu") == {}


@pytest.mark.slow
def test_training_compiled_with_the_options_computes_what_the_default_compile_does(tmp_path):
    ctx = SuiteContext.build(load_suite(ROOT / "tests" / "assets" / "gridworld_npz.yaml"))
    config = config_for_suite(
        ctx,
        beta=0.01,
        num_envs=32,
        num_steps=20,
        total_timesteps=32 * 20 * 6,
        warmup_samples=32,
        predictor_batch=32,
        buffer_policies=8,
        episodes_per_policy=16,
        predictor_layers=1,
    )
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    assert fns.compiler_options == PREDICTOR_OPTIONS
    spec = TrainSpec(config=config, seed=0, num_seeds=1, checkpoint_every=3)
    runs = {}
    for name, options in (("training", None), ("default", {})):
        out = tmp_path / name
        [bundle_path] = run_training(spec, ctx, out, compiler_options=options)
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        runs[name] = (rows, load_bundle(bundle_path))
    (rows, bundle), (default_rows, default_bundle) = runs["training"], runs["default"]
    assert bundle.metadata.training["compiler_options"] == PREDICTOR_OPTIONS  # what each update was compiled with
    assert default_bundle.metadata.training["compiler_options"] == {}
    assert sum(row["predictor_active"] for row in rows) >= 2 and sum(row["penalty_active"] for row in rows) >= 2
    for row, default_row in zip(rows, default_rows, strict=True):
        for field, value in row.items():
            np.testing.assert_allclose(value, default_row[field], rtol=1e-4, atol=1e-5, err_msg=field)
    policy_leaves = zip(*(jax.tree_util.tree_leaves(b.policy_params) for b in (bundle, default_bundle)), strict=True)
    for leaf, default_leaf in policy_leaves:
        np.testing.assert_allclose(leaf, default_leaf, rtol=1e-4, atol=1e-5)
    # The predictor compared by its values: the attention's key bias has an exactly zero gradient
    # (softmax ignores a shift shared by all keys), so Adam turns its rounding noise into steps that
    # differ between compiles and change no value. That they differ shows the options took effect.
    start_obs = fns.start_obs
    k = start_obs.shape[0]
    returns = jax.random.uniform(jax.random.PRNGKey(1), (k, k))
    values = [
        b.predictor.batch_values(
            b.predictor_params, np.broadcast_to(start_obs, (k, *start_obs.shape)), returns, start_obs
        )
        for b in (bundle, default_bundle)
    ]
    np.testing.assert_allclose(values[0], values[1], rtol=1e-4, atol=1e-5)
    predictor_leaves = zip(
        *(jax.tree_util.tree_leaves(b.predictor_params) for b in (bundle, default_bundle)), strict=True
    )
    assert any(not np.array_equal(leaf, default_leaf) for leaf, default_leaf in predictor_leaves)
