"""Population co-learning (`TrainConfig.population_copies`): the perturbations of a copy, and a
run whose predictor also fits perturbed copies' triples, resumed exactly."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ROOT
from evagate.evaluation.measure import SuiteContext
from evagate.nets.gaussian import GaussianMLPPolicy
from evagate.nets.kinds import noisy_params, perturbed_action
from evagate.nets.policy import CategoricalMLPPolicy
from evagate.suite import load_suite
from evagate.train.config import TrainConfig
from evagate.train.driver import TrainSpec, config_for_suite, load_checkpoint, run_training, train_fns
from evagate.train.population import draw_perturbation

SUITE = ROOT / "suites" / "breakout.yaml"


@pytest.mark.slow
def test_a_copy_acts_at_its_temperature_and_mixing():
    policy = CategoricalMLPPolicy(observation_shape=(4,), num_actions=3, hidden=8, layers=1)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    params["params"]["Dense_2"]["bias"] = np.array([2.0, 0.0, -2.0], np.float32)
    obs = jnp.zeros(4)
    keys = jax.random.split(jax.random.PRNGKey(1), 40_000)
    actions = np.asarray(jax.vmap(lambda k: perturbed_action(policy, params, obs, k, 2.0, 0.3))(keys))
    logits = np.asarray(policy.logits_and_value(params, obs)[0], np.float64) / 2.0
    expected = 0.7 * np.exp(logits) / np.exp(logits).sum() + 0.1
    np.testing.assert_allclose(np.bincount(actions, minlength=3) / len(actions), expected, atol=0.01)

    gaussian = GaussianMLPPolicy(observation_shape=(4,), action_dim=2, hidden=8, layers=1)
    gparams = jax.device_get(gaussian.init(jax.random.PRNGKey(0)))
    samples = np.asarray(jax.vmap(lambda k: perturbed_action(gaussian, gparams, obs, k, 3.0, 0.0))(keys))
    np.testing.assert_allclose(samples.std(0), 3.0, rtol=0.03)  # log_std starts at 0: std 1, times 3
    boxed = np.asarray(jax.vmap(lambda k: perturbed_action(gaussian, gparams, obs, k, 1.0, 1.0))(keys))
    assert np.abs(boxed).max() <= 1.0 and abs(boxed.var(0).mean() - 1 / 3) < 0.01  # uniform on [-1, 1]


def test_perturbations_are_drawn_evenly_and_from_older_snapshots_only():
    config = TrainConfig(population_snapshots=4, max_temperature=4.0, max_epsilon=0.8, max_noise=0.5)
    keys = jax.random.split(jax.random.PRNGKey(2), 4000)
    none_yet = jax.vmap(lambda k: draw_perturbation(k, config, jnp.int32(0)))(keys)
    assert np.all(np.asarray(none_yet.snapshot) == -1)  # nothing older than the current policy yet
    drawn = jax.vmap(lambda k: draw_perturbation(k, config, jnp.int32(10)))(keys)
    snapshot, temperature = np.asarray(drawn.snapshot), np.asarray(drawn.temperature)
    epsilon, noise = np.asarray(drawn.epsilon), np.asarray(drawn.noise)
    # With 10 pushed into a ring of 4, whose newest slot is the current policy: 3 older ones.
    assert set(snapshot.tolist()) == {-1, 0, 1, 2} and abs(np.mean(snapshot >= 0) - 0.5) < 0.03
    kinds = np.stack([temperature > 1.0, epsilon > 0.0, noise > 0.0])
    assert kinds.sum(0).max() <= 1  # one perturbation at a time
    np.testing.assert_allclose(kinds.mean(1), 0.25, atol=0.03)
    assert temperature.max() <= 4.0 and epsilon.max() <= 0.8 and noise.max() <= 0.5


@pytest.mark.slow
def test_parameter_noise_leaves_the_observation_normaliser_alone():
    policy = GaussianMLPPolicy(observation_shape=(3,), action_dim=2, hidden=8, layers=1)
    params = jax.device_get(policy.init(jax.random.PRNGKey(0)))
    noisy = noisy_params(params, jnp.float32(0.5), jax.random.PRNGKey(3))
    for a, b in zip(
        jax.tree_util.tree_leaves(params["obs_norm"]), jax.tree_util.tree_leaves(noisy["obs_norm"]), strict=False
    ):
        np.testing.assert_array_equal(a, b)
    kernel, moved = params["network"]["params"]["Dense_0"]["kernel"], noisy["network"]["params"]["Dense_0"]["kernel"]
    np.testing.assert_allclose(np.std(moved - kernel), 0.5 * np.std(kernel), rtol=0.3)


@pytest.fixture(scope="module")
def population_run(tmp_path_factory):
    ctx = SuiteContext.build(load_suite(SUITE))
    config = config_for_suite(
        ctx,
        predictor_layers=1,  # the claims are the population's; a smaller predictor compiles faster
        num_envs=32,
        num_steps=32,
        total_timesteps=32 * 32 * 12,
        beta=0.01,
        warmup_samples=256,
        predictor_batch=64,
        buffer_policies=16,
        episodes_per_policy=32,
        population_copies=2,
        population_every=5,
        population_episodes=8,
        population_slots=16,
        population_snapshots=4,
    )
    spec = TrainSpec(config=config, seed=0, num_seeds=1, checkpoint_every=6)
    out = tmp_path_factory.mktemp("population")
    bundles = run_training(spec, ctx, out)
    return ctx, spec, out, bundles


@pytest.mark.slow
def test_a_population_run_fills_its_buffer_and_resumes_exactly(population_run, tmp_path):
    ctx, spec, out, _ = population_run
    fns, _ = train_fns(spec, ctx, None)
    template = jax.jit(jax.vmap(fns.init))(jax.vmap(jax.random.PRNGKey)(np.arange(1)))
    state, _ = load_checkpoint(out, template)
    population = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), state.population)
    # 12 updates, a round before updates 0, 5, 10: 3 rounds of 2 copies, 8 whole episodes each.
    assert int(state.snapshot_count[0]) == 3 and int(population.valid.sum()) == 3 * 2 * 8
    assert sorted(set(population.policy_index[population.valid].tolist())) == [0, 5, 10]
    # A copy's eight episodes share its Xi_A: Breakout's assessment returns, 0..H_A bricks.
    filled = population.valid.any(axis=1)
    xi = population.assess_returns[filled]
    assert np.all(xi == xi[:, :1]) and 0 <= xi.min() and xi.max() <= spec.config.assessment_horizon
    returns = population.returns[population.valid]
    assert np.all(returns >= 0) and returns.max() > 0  # some copy broke a brick

    resumed_out = tmp_path / "resumed"
    assert run_training(spec, ctx, resumed_out, stop_after=6) == []
    [resumed] = run_training(spec, ctx, resumed_out, resume=True)
    rows = lambda folder: [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert rows(resumed_out) == rows(out)
    again, _ = load_checkpoint(resumed_out, template)
    for a, b in zip(
        jax.tree_util.tree_leaves(state.population), jax.tree_util.tree_leaves(again.population), strict=False
    ):
        np.testing.assert_array_equal(a, b)


def test_population_copies_need_a_co_learned_predictor(cli, tmp_path):
    result = cli(
        "train",
        "--suite",
        SUITE,
        "--out",
        tmp_path / "run",
        "--steps",
        "1000",
        "--predictor",
        f"frozen:{ROOT / 'policies' / 'minatar' / 'breakout-eva.ckpt'}",
        "--population-copies",
        "2",
    )
    assert result.exit_code == 2 and "--population-copies" in result.output
