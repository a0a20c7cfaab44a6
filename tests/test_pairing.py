"""TrainConfig.assessment_pairing: which policy's Xi_A a Monte Carlo return is paired with.

On the 4x4 gridworld (20-step episodes, gamma 1: the discount centre is step 10) with 4 steps per
update, an episode spans several updates, so the two pairings name different policies."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import ROOT
from evagate.errors import InputError
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.artifacts import calibration_entries
from evagate.train.config import calibration_slots, pairing_age, pairing_lag_updates
from evagate.train.driver import config_for_suite
from evagate.train.eva_a2c import make_train

SUITE = ROOT / "tests" / "assets" / "gridworld_npz.yaml"
STEPS_PER_UPDATE, UPDATES = 4, 20


def run_updates(pairing: str):
    ctx = SuiteContext.build(load_suite(SUITE))
    config = config_for_suite(
        ctx,
        num_envs=32,
        num_steps=STEPS_PER_UPDATE,
        assessment_pairing=pairing,
        warmup_samples=10**6,
        buffer_policies=UPDATES,
        episodes_per_policy=16,
        predictor_layers=1,
    )  # the predictor never runs: a small one compiles faster
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    state = fns.init(jax.random.PRNGKey(0))
    update = jax.jit(fns.update)
    for _ in range(UPDATES):
        state, _ = update(state)
    return config, jax.device_get(state), fns


@pytest.fixture(scope="module")
def runs():
    """Each pairing's 20 updates, shared by the tests."""
    return {pairing: run_updates(pairing) for pairing in ("end", "centre")}


def test_the_centre_of_the_discount_weights():
    ctx = SuiteContext.build(load_suite(SUITE))
    assert pairing_age(config_for_suite(ctx, assessment_pairing="centre")) == 10  # (0 + ... + 19) / 20 = 9.5
    assert pairing_age(config_for_suite(ctx, assessment_pairing="centre", gamma=0.99, deployment_horizon=1000)) == 99
    assert pairing_age(config_for_suite(ctx)) == 20  # "end": every step re-pairs
    with pytest.raises(InputError) as refused:  # refused when the config is made
        pairing_age(config_for_suite(ctx, assessment_pairing="start"))
    assert refused.value.field == "assessment_pairing"


@pytest.mark.parametrize("pairing", ["end", "centre"])
@pytest.mark.slow
def test_episodes_in_progress_carry_the_policy_of_their_pairing_step(pairing, runs):
    """An episode of age a after U updates took its step of age min(a - 1, centre) in update
    floor((U T - a + that age) / T): the policy that acted then is its pair."""
    config, state, _ = runs[pairing]
    age, policy = state.episodes.age, state.episodes.pair_policy
    started = age >= 1  # reset episodes (age 0) have not acted yet
    pair_step_age = np.minimum(age - 1, pairing_age(config))
    expected = (UPDATES * STEPS_PER_UPDATE - age + pair_step_age) // STEPS_PER_UPDATE
    assert started.sum() >= 16
    np.testing.assert_array_equal(policy[started], expected[started])
    if pairing == "centre":
        assert (policy[age > pairing_age(config) + STEPS_PER_UPDATE] < UPDATES - 1).any()


@pytest.mark.slow
def test_buffer_entries_hold_their_pair_policy_and_its_xi(runs):
    """ "end" pairs each finished episode with the update it ended in (Algorithm 1); "centre" with an
    earlier one for episodes that ran past their centre. Held-out policies' episodes never enter the fit."""
    for pairing in ("end", "centre"):
        config, state, _ = runs[pairing]
        fit, held = state.buffer, state.calibration
        assert fit.valid.sum() >= 20 and held.valid.sum() >= 3
        fit_policy, held_policy = fit.policy_index[fit.valid], held.policy_index[held.valid]
        assert np.all(fit_policy % config.calibration_every != config.calibration_every - 1)
        assert np.all(held_policy % config.calibration_every == config.calibration_every - 1)
        # One Xi_A per policy, whichever slot holds its episodes.
        for index in np.unique(fit_policy):
            xis = fit.assess_returns[fit.valid & (fit.policy_index == index)]
            np.testing.assert_array_equal(xis, np.broadcast_to(xis[0], xis.shape))
        if pairing == "end":  # one slot per fitted update: every episode in a slot names that update
            for slot in range(fit.valid.shape[0]):
                assert len(np.unique(fit.policy_index[slot][fit.valid[slot]])) <= 1
        else:  # some slot holds episodes paired with different, earlier policies
            assert any(
                len(np.unique(fit.policy_index[slot][fit.valid[slot]])) > 1 for slot in range(fit.valid.shape[0])
            )


@pytest.mark.slow
def test_calibration_keeps_the_held_out_policies_whose_episodes_have_all_ended(runs):
    """Held out: updates 4, 9, 14, 19 of 20. "end": each policy's episodes end in its own update, so
    all four count. "centre": an episode paired at age 10 may run 9 more steps (3 updates of 4), so
    policy 19's are still running and it is left out; the ring is sized to hold the others whole."""
    for pairing, expected in (("end", [4, 9, 14, 19]), ("centre", [4, 9, 14])):
        config, state, fns = runs[pairing]
        assert pairing_lag_updates(config) == (0 if pairing == "end" else 3)
        assert state.calibration.valid.shape[0] == calibration_slots(config)
        entries = calibration_entries(fns, state, "test")
        assert [int(e.checkpoint.split("update ")[1].split()[0]) for e in entries] == expected
        held = state.calibration
        for entry, index in zip(entries, expected, strict=False):
            mine = held.valid & (held.policy_index == index)
            assert entry.episodes == mine.sum() and entry.value == pytest.approx(held.returns[mine].mean())


@pytest.mark.slow
def test_finished_episodes_carry_the_start_state_each_episode_began_from():
    """s_D of every kept episode, against a replay of the batch on the host: an env's episode
    starts from the state the batch began with, then from the observation after each `done`."""
    from evagate.train.co_learning import finished_episodes
    from evagate.train.parts import make_parts
    from evagate.train.rollouts import collect_batch

    ctx = SuiteContext.build(load_suite(ROOT / "suites" / "cartpole.yaml"))  # random starts: every s_D differs
    config = config_for_suite(ctx, num_envs=8, num_steps=80, episodes_per_policy=12, predictor_layers=1)
    fns = make_train(config, ctx.deployment, ctx.assessment, ctx.start_states)
    parts = make_parts(config, ctx.deployment, ctx.assessment, ctx.start_states)
    state = jax.jit(fns.update)(fns.init(jax.random.PRNGKey(3)))[0]  # some episodes already running
    _, batch = jax.jit(lambda s: collect_batch(parts, s, jax.numpy.zeros(ctx.k), jax.random.PRNGKey(4)))(state)
    finished = jax.device_get(jax.jit(lambda b, e: finished_episodes(b, e, 12))(batch, state.episodes))
    obs, done, counted = (np.asarray(x) for x in (batch.obs, batch.done, batch.counted))
    current = np.asarray(state.episodes.start_obs).copy()
    started_inside = np.zeros(config.num_envs, bool)
    expected, inside = [], []
    for t in range(config.num_steps):
        for env in range(config.num_envs):
            if done[t, env] and counted[t, env]:
                expected.append(current[env].copy())
                inside.append(started_inside[env])
            if done[t, env] and t + 1 < config.num_steps:
                current[env], started_inside[env] = obs[t + 1, env], True
    assert len(expected) >= 12 and int(finished.valid.sum()) == 12  # an untrained policy's episodes are short
    np.testing.assert_array_equal(finished.start_obs, np.stack(expected[:12]))
    assert 0 < sum(inside[:12]) < 12  # both kinds of start are among the kept episodes
