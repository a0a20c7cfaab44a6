"""The XLA options `evagate train` compiles an update with (`update_compiler_options`): single-
threaded Eigen in place of YNNPACK for the predictor's tiny products, on CPU, wherever the update
fits the predictor or differentiates it; XLA's defaults everywhere else. Compiled with them, an
EvA-RL update on the jittable gridworld computes what the default compile computes, to float32
rounding."""

from __future__ import annotations

import jax
import numpy as np

from conftest import ROOT
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.config import TrainConfig
from evagate.train.driver import config_for_suite
from evagate.train.eva_a2c import make_train, update_compiler_options

PREDICTOR_OPTIONS = {"xla_cpu_multi_thread_eigen": False, "xla_cpu_experimental_ynn_fusion_type": ""}


def test_the_predictor_options_apply_where_the_update_runs_the_predictor():
    cpu = lambda **fields: update_compiler_options(TrainConfig(**fields), "cpu")  # noqa: E731
    assert cpu(beta=0.01) == PREDICTOR_OPTIONS  # EvA-RL: the fit and the penalty
    assert cpu(beta=0.0) == PREDICTOR_OPTIONS  # A2C beside a co-learned predictor: the fit
    assert cpu(beta=0.01, co_learn=False) == PREDICTOR_OPTIONS  # a frozen predictor: the penalty
    assert cpu(beta=0.0, predictor_updates=0) == {}  # the predictor is only evaluated
    assert cpu(beta=0.0, co_learn=False, track_predictor=False) == {}  # plain A2C
    assert update_compiler_options(TrainConfig(beta=0.01), "gpu") == {}


def test_an_update_compiled_with_the_options_computes_what_the_default_compile_does():
    ctx = SuiteContext.build(load_suite(ROOT / "tests" / "assets" / "gridworld_npz.yaml"))
    config = config_for_suite(
        ctx,
        beta=0.01,
        num_envs=32,
        num_steps=20,
        warmup_samples=32,
        predictor_batch=32,
        buffer_policies=8,
        episodes_per_policy=16,
        predictor_layers=1,
    )
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    assert fns.compiler_options == PREDICTOR_OPTIONS
    k = fns.start_obs.shape[0]
    returns = jax.random.uniform(jax.random.PRNGKey(1), (k, k))
    predict = jax.jit(
        lambda params: fns.predictor.batch_values(
            params, jax.numpy.broadcast_to(fns.start_obs, (k, *fns.start_obs.shape)), returns, fns.start_obs
        )
    )
    runs = {}
    for name, options in (("default", {}), ("training", fns.compiler_options)):
        update, state = jax.jit(fns.update, compiler_options=options), fns.init(jax.random.PRNGKey(0))
        history = []
        for _ in range(6):
            state, metrics = update(state)
            history.append(jax.device_get(metrics))
        # The predictor compared by its values, not its parameters: the attention's key bias has an
        # exactly zero gradient (softmax ignores a shift shared by all keys), so Adam turns its
        # rounding noise into steps that differ between compiles and change no value.
        values = predict(state.predictor_params)
        runs[name] = (jax.device_get(state.policy_params), jax.device_get(values), history)
    assert sum(float(m["predictor_active"]) for m in runs["default"][2]) >= 2  # the fit ran
    assert sum(float(m["penalty_active"]) for m in runs["default"][2]) >= 2  # and the penalty
    for default, training in zip(
        jax.tree_util.tree_leaves(runs["default"]), jax.tree_util.tree_leaves(runs["training"]), strict=True
    ):
        np.testing.assert_allclose(training, default, rtol=1e-4, atol=1e-5)
