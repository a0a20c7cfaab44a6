"""EvA-RL on Brax at a tiny budget: the trainer's continuous path (Gaussian policy, observation
normalizer, staggered episodes, the penalty's chain-rule term through Gaussian log-densities)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import ROOT
from evagate.bundle import load_bundle
from evagate.envs.registry import make_env
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.driver import TrainSpec, config_for_suite, run_training

pytest.importorskip("brax")

SUITE = ROOT / "tests" / "assets" / "reacher_short.yaml"
UPDATES = 300


@pytest.fixture(scope="module")
def reacher_run(tmp_path_factory):
    ctx = SuiteContext.build(load_suite(SUITE))
    # Many small updates learn fastest at a tiny budget, and at this one learning is weak: 64 x 5 for
    # 300 updates at LR 2e-3 takes J from -49.1 to -44.4, -46.1 and -48.9 (seeds 0, 1, 2) under the
    # tests' XLA flags, and to -55.7, -41.1 and -69.1 at XLA's defaults (the runs agree to 1e-3 for
    # 60 updates, then rounding, amplified, sends them apart). At 1e-3: -48.8, -47.5, -47.0. So this
    # test asks for 5% and 5 standard errors of seed 0 at the tests' flags: it holds the continuous
    # path to one known run, and a change that moves the run's rounding can fail it without a defect.
    # At 3e-3 learning was not monotone (the Gaussian's mean can drift past the clipped control
    # range, where the control cost no longer pulls it back).
    config = config_for_suite(
        ctx,
        num_envs=64,
        num_steps=5,
        total_timesteps=64 * 5 * UPDATES,
        beta=5e-4,
        lr=2e-3,
        anneal_lr=False,
        warmup_samples=64,
        predictor_batch=64,
        buffer_policies=32,
        predictor_layers=1,
    )
    out = tmp_path_factory.mktemp("reacher")
    [bundle] = run_training(TrainSpec(config=config, checkpoint_every=50), ctx, out)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return config, rows, bundle


@pytest.mark.slow
def test_reacher_return_improves(reacher_run):
    """The trained policy's J (256 episodes of the 50-step suite, common random numbers) against
    the same network's at initialisation; training episodes alone are too noisy at this budget."""
    import jax

    from evagate.envs.rollout import deployment_fn

    config, rows, bundle_path = reacher_run
    assert config.stagger_episodes and config.hidden == 256 and config.ent_coef == 0.0  # the Brax defaults
    bundle = load_bundle(bundle_path)
    env = make_env("brax:reacher")
    params = env.with_time_limit(env.default_params(), 50)
    run = deployment_fn(env, bundle.policy, 50, 0.99, 256)
    initial = np.asarray(run(bundle.policy.init(jax.random.PRNGKey(0)), params, jax.random.PRNGKey(7))[1])
    trained = np.asarray(run(bundle.policy_params, params, jax.random.PRNGKey(7))[1])
    standard_error = np.sqrt((initial.var() + trained.var()) / 256)
    assert trained.mean() > initial.mean() + 0.05 * abs(initial.mean()), (initial.mean(), trained.mean())
    assert trained.mean() - initial.mean() > 5 * standard_error
    assert rows[-1]["entropy"] < rows[0]["entropy"] - 0.2  # the policy's spread shrinks: less control cost


@pytest.mark.slow
def test_predictor_and_penalty_run_and_the_bundle_holds_the_normalizer(reacher_run):
    _, rows, bundle_path = reacher_run
    assert rows[-1]["predictor_active"] == 1.0 and rows[-1]["penalty_active"] == 1.0
    assert np.isfinite([r["penalty"] for r in rows]).all()
    bundle = load_bundle(bundle_path)
    assert bundle.metadata.policy.kind == "gaussian-mlp"
    stats = bundle.policy_params["obs_norm"]
    assert float(stats["count"]) > 64 * 5 * UPDATES  # every observation of the run
    assert np.all(np.asarray(stats["var"]) > 0) and not np.allclose(stats["mean"], 0.0)
