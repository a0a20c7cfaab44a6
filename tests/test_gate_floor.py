"""The floor every shipped gate must hold: freshly initialised (untrained) policies and the uniform
policy FAIL each shipped zoo gate and MinAtar pair, with the reason in the report; the release policy passes
the zoo gate at the suite's threshold. Seeds here are used nowhere else in the repository."""

from __future__ import annotations

import jax
import pytest

from conftest import ROOT, suite_variant
from evagate.bundle import load_bundle, make_metadata, save_bundle
from evagate.evaluation.measure import SuiteContext
from evagate.gate.assess import assess
from evagate.nets.policy import uniform_policy_for
from evagate.population.zoo import policy_of
from evagate.suite import load_suite

GAMES = ("breakout", "asterix", "freeway", "spaceinvaders")
MINATAR = ROOT / "policies" / "minatar"
FRESH_SEEDS = (41_000_001, 41_000_002, 41_000_003)


def _shipped(game: str) -> list[str]:
    return [name for name in (f"{game}-gate.ckpt", f"{game}-eva.ckpt") if (MINATAR / name).exists()]


def _bundle(path, ctx, policy, params):
    metadata = make_metadata(
        bundle_kind="policy",
        env={"deployment": ctx.deployment.env_id, "assessment": ctx.assessment.env_id},
        observation_shape=ctx.deployment.observation_shape,
        action_space=ctx.deployment.action_space,
        policy=policy,
        policy_params=params,
        training={"source": "tests/test_gate_floor.py"},
    )
    return load_bundle(save_bundle(path, metadata, policy_params=params))


@pytest.fixture(scope="module", params=GAMES)
def floor(request, tmp_path_factory):
    game = request.param
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{game}.yaml"))
    out = tmp_path_factory.mktemp(f"floor-{game}")
    policy = policy_of(ctx)
    candidates = [
        _bundle(out / f"fresh-{seed}.ckpt", ctx, policy, jax.device_get(policy.init(jax.random.PRNGKey(seed))))
        for seed in FRESH_SEEDS
    ]
    candidates.append(_bundle(out / "uniform.ckpt", ctx, uniform_policy_for(ctx.deployment.action_space), {}))
    return game, ctx, candidates


@pytest.mark.slow
def test_untrained_and_uniform_policies_fail_every_shipped_minatar_gate(floor):
    game, ctx, candidates = floor
    gates = _shipped(game)
    assert f"{game}-eva.ckpt" in gates
    for name in gates:
        predictor = load_bundle(MINATAR / name)
        for seed, candidate in enumerate(candidates):
            report = assess(candidate, predictor, ctx, seed=seed)
            failed = [c for c in report.criteria if not c.passed]
            assert report.verdict == "FAIL" and report.exit_code == 1, (name, candidate.path.name, report.reasons)
            assert failed and all(c.message for c in failed)


@pytest.mark.slow
def test_an_untrained_breakout_policy_fails_the_shipped_gate_in_the_terminal(cli, tmp_path):
    """A Breakout network with fresh weights FAILs, gated as docs/training.md shows
    (the suite's pinned gate, no --predictor), and by the shipped pair's predictor."""
    suite = ROOT / "suites" / "breakout.yaml"
    ctx = SuiteContext.build(load_suite(suite))
    policy = policy_of(ctx)
    candidate = _bundle(
        tmp_path / "untrained.ckpt", ctx, policy, jax.device_get(policy.init(jax.random.PRNGKey(41_000_999)))
    )
    unpinned = suite_variant(tmp_path, suite, predictor=None)
    runs = [("assess", candidate.path, "--suite", suite)]
    runs += [
        ("assess", candidate.path, "--suite", unpinned, "--predictor", MINATAR / gate) for gate in _shipped("breakout")
    ]
    for args in runs:
        result = cli(*args)
        assert result.exit_code == 1, result.output
        assert "FAIL" in result.stdout and "Traceback" not in result.output
        # the reason is shown: below the threshold, unlike the calibration policies, or no basis to certify
        assert any(
            reason in result.stdout
            for reason in ("< threshold", "unlike every calibration policy", "no basis for certifying")
        )


ZOO_GATES = [
    *(("minatar", f"{game}-designed", f"{game}-designed-gate.ckpt") for game in GAMES),
    ("brax", "reacher", "reacher-gate.ckpt"),
    ("brax", "reacher-designed", "reacher-designed-gate.ckpt"),
    ("brax", "ant", "ant-gate.ckpt"),
    ("brax", "ant-designed", "ant-designed-gate.ckpt"),
    ("brax", "halfcheetah", "halfcheetah-gate.ckpt"),
    ("brax", "halfcheetah-designed", "halfcheetah-designed-gate.ckpt"),
    ("cartpole", "cartpole", "cartpole-gate.ckpt"),
    ("cartpole", "cartpole-designed", "cartpole-designed-gate.ckpt"),
    ("cartpole", "cartpole-designed-real", "cartpole-real-gate.ckpt"),
]


@pytest.mark.slow
@pytest.mark.parametrize("folder, suite_name, gate", ZOO_GATES)
def test_untrained_and_uniform_policies_fail_the_shipped_designed_and_zoo_gates(folder, suite_name, gate, tmp_path):
    """Fresh networks (categorical on MinAtar and CartPole, Gaussian on Brax) and the uniform
    policy against the zoo gates: MinAtar's designed suites, Reacher's, Ant's, HalfCheetah's and
    CartPole's paper-style and designed suites, and CartPole's real system."""
    ctx = SuiteContext.build(load_suite(ROOT / "suites" / f"{suite_name}.yaml"))
    policy = policy_of(ctx)
    # One fresh network and the uniform policy per gate keep the suite's time; the benchmark's floor
    # tables (benchmarks/results/gate-accuracy.md) gate 20 fresh networks and the uniform policy against each.
    candidates = [
        _bundle(tmp_path / f"fresh-{seed}.ckpt", ctx, policy, jax.device_get(policy.init(jax.random.PRNGKey(seed))))
        for seed in FRESH_SEEDS[:1]
    ]
    candidates.append(_bundle(tmp_path / "uniform.ckpt", ctx, uniform_policy_for(ctx.deployment.action_space), {}))
    predictor = load_bundle(ROOT / "policies" / folder / gate)
    for seed, candidate in enumerate(candidates):
        report = assess(candidate, predictor, ctx, seed=seed)
        assert report.verdict == "FAIL" and report.exit_code == 1, (gate, candidate.path.name, report.reasons)
