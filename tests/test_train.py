"""train/eva_a2c.py + train/driver.py at tiny budgets on Breakout: learning, co-learning, resume, seeds.

One run (80 updates of 32 envs x 32 steps, about 25 s) is shared by the tests; the compiled
update is cached, so the interrupted-and-resumed run does not compile again. Vmapped seeds have
their own, smaller run."""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import numpy as np
import pytest

from conftest import ROOT, pinned, suite_variant
from evagate.bundle import load_bundle
from evagate.errors import InputError
from evagate.evaluation.measure import SuiteContext
from evagate.suite import load_suite
from evagate.train.artifacts import calibration_entries
from evagate.train.driver import (
    TrainSpec,
    config_for_suite,
    predictor_never_started,
    run_training,
    train_fns,
)

SUITE = ROOT / "suites" / "breakout.yaml"
GRIDWORLD_SUITE = ROOT / "tests" / "assets" / "gridworld_npz.yaml"  # jittable, and quick to compile
RANDOM_POLICY_RETURN = 0.45  # measured: a uniform policy scores 0.38-0.50 per Breakout episode


# The small run of the vmapped seeds-and-betas test, on the gridworld with a one-layer predictor:
# the claim is about the vmapped cells, and the smaller program compiles faster.
SEEDS_CONFIG = dict(
    predictor_layers=1,
    num_envs=16,
    num_steps=32,
    total_timesteps=16 * 32 * 12,
    beta=0.01,
    warmup_samples=64,
    predictor_batch=32,
    buffer_policies=8,
    episodes_per_policy=16,
    penalty_starts=16,
)

# Every test here trains (a shared run, or its own): the module is in the slow tier.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def ctx() -> SuiteContext:
    return SuiteContext.build(load_suite(SUITE))


@pytest.fixture(scope="session")
def spec(ctx) -> TrainSpec:
    config = config_for_suite(
        ctx,
        num_envs=32,
        num_steps=32,
        total_timesteps=32 * 32 * 80,
        beta=0.01,
        warmup_samples=256,
        predictor_batch=64,
        buffer_policies=16,
        episodes_per_policy=32,
        predictor_layers=2,  # the claims are the trainer's; a shallower predictor compiles faster
    )
    return TrainSpec(config=config, seed=0, num_seeds=1, checkpoint_every=20)


@pytest.fixture(scope="session")
def run(spec, ctx, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    bundles = run_training(spec, ctx, out)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return out, bundles, rows


def test_return_rises_above_a_random_policy(run):
    _, _, rows = run
    for seed in (0,):
        returns = [r["episodic_return"] for r in rows if r["seed"] == seed]
        assert len(returns) == 80
        assert np.mean(returns[:5]) < RANDOM_POLICY_RETURN + 0.15  # starts near uniform
        assert np.mean(returns[-10:]) > 2 * RANDOM_POLICY_RETURN + 0.5, returns[-10:]


def test_penalty_and_predictor_switch_on_after_warm_up(run, spec):
    _, _, rows = run
    active = [r for r in rows if r["seed"] == 0]
    assert active[0]["predictor_active"] == 0.0 and active[0]["penalty_active"] == 0.0
    assert active[-1]["predictor_active"] == 1.0 and active[-1]["penalty_active"] == 1.0
    # The penalty evaluates a fixed number of episode starts, all of them when there are fewer.
    penalized = [r for r in active if r["penalty_active"]]
    assert all(r["penalty_starts"] == min(spec.config.penalty_starts, r["episode_starts"]) for r in penalized)
    assert any(r["episode_starts"] > r["penalty_starts"] for r in penalized)


def test_co_learned_predictor_beats_its_initialisation_on_held_out_policies(run, spec, ctx):
    """The predictor's error on held-out policies' episodes falls with co-learning."""
    out, bundles, _ = run
    fns, _ = train_fns(spec, ctx, None)
    bundle = load_bundle(bundles[0])
    entries = bundle.metadata.calibration["policies"]
    assert bundle.metadata.calibration["method"] == "held-out" and len(entries) >= 8
    trained = np.mean([e["squared_error"] for e in entries])
    # The same held-out data, scored by the predictor as it was initialised.
    from evagate.train.driver import load_checkpoint

    # The seed-0 initial state, with the run's leading seed axis; fns.init is the driver's own
    # (train_fns caches it), so its compiled initialiser is reused.
    template = jax.tree_util.tree_map(lambda x: x[None], jax.jit(fns.init)(jax.random.PRNGKey(0)))
    state, _ = load_checkpoint(out, template)
    seed0 = jax.tree_util.tree_map(lambda x: x[0], state)
    initial = seed0.replace(predictor_params=jax.tree_util.tree_map(lambda x: x[0], template.predictor_params))
    untrained = np.mean([e.squared_error for e in calibration_entries(fns, initial, "init")])
    # Measured 1.82 against 5.57 at this budget; the floor is the returns' own variance.
    assert trained < 0.75 * untrained, (trained, untrained)


def test_resume_reproduces_the_uninterrupted_run_exactly(run, spec, ctx, tmp_path, caplog):
    """Killed after its second checkpoint and resumed: the same metrics and weights, and in one
    process the resumed state (restored from disk) calls the update compiled for the fresh run."""
    straight_out, straight_bundles, straight_rows = run
    out = tmp_path / "resumed"
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        assert run_training(spec, ctx, out, stop_after=40) == []
        with pytest.raises(InputError, match="--resume"):
            run_training(spec, ctx, out)
        resumed = run_training(spec, ctx, out, resume=True)
    assert not [r for r in caplog.records if "jit(update)" in r.getMessage()]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows == straight_rows
    for mine, theirs in zip(resumed, straight_bundles, strict=False):
        a, b = load_bundle(mine), load_bundle(theirs)
        for x, y in zip(
            jax.tree_util.tree_leaves((a.policy_params, a.predictor_params)),
            jax.tree_util.tree_leaves((b.policy_params, b.predictor_params)),
            strict=False,
        ):
            np.testing.assert_array_equal(x, y)


class Killed(BaseException):
    """Stands for the process dying at that point (not an Exception: nothing may catch it)."""


def test_a_kill_between_the_metrics_and_the_checkpoint_loses_no_rows(run, spec, ctx, tmp_path, monkeypatch):
    """Each checkpoint writes two files; killed between the two of the second checkpoint and
    resumed, the run's metrics are the uninterrupted run's, row for row."""
    from evagate.train import driver

    _, _, straight_rows = run
    out = tmp_path / "killed"
    writes = []

    def counted(write):
        def wrapper(*args, **kwargs):
            another_file = write is real_text and not str(args[0]).endswith("metrics.jsonl")
            result = write(*args, **kwargs)
            if not another_file:
                writes.append(write.__name__)
                if len(writes) == 3:  # the first write of the second checkpoint is done
                    raise Killed
            return result

        return wrapper

    real_text, real_checkpoint = driver.write_text_atomic, driver.save_checkpoint
    monkeypatch.setattr(driver, "write_text_atomic", counted(real_text))
    monkeypatch.setattr(driver, "save_checkpoint", counted(real_checkpoint))
    with pytest.raises(Killed):
        run_training(spec, ctx, out, stop_after=40)
    monkeypatch.undo()
    run_training(spec, ctx, out, resume=True)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows == straight_rows


def test_a_second_writer_of_a_run_is_refused_and_a_killed_write_is_no_obstacle(spec, ctx, tmp_path):
    from evagate.runtime.atomic import exclusive_lock, hidden_sibling

    out = tmp_path / "run"
    with exclusive_lock(hidden_sibling(out.absolute(), "lock"), "trained", str(out)):
        with pytest.raises(InputError, match="is being trained by another evagate process"):
            run_training(spec, ctx, out, stop_after=20)
    # What a kill during the first checkpoint's write leaves: orbax's staging folder alone.
    leftover = out / ".checkpoint.tmp-0bc64b8f.orbax-checkpoint-tmp-1766650000"
    leftover.mkdir(parents=True)
    assert run_training(spec, ctx, out, stop_after=20) == []
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint", "metrics.jsonl"]


def test_resume_with_another_configuration_is_refused(run, spec, ctx, tmp_path):
    out = tmp_path / "other"
    run_training(spec, ctx, out, stop_after=4)
    # Stopped before the warm-up's 256 pairs (4 updates keep at most 4 x 32): `evagate train` would
    # warn that the predictor never started, with what the buffer held; the whole run's did start.
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    [warning] = predictor_never_started(out, spec)
    assert f"held at most {max(int(r['buffer_pairs']) for r in rows)} of the 256 Monte Carlo pairs" in warning
    assert 0 < rows[-1]["buffer_pairs"] < 256 and "(seed 0)" in warning
    assert predictor_never_started(run[0], spec) == []
    other = TrainSpec(config=spec.config, seed=5, num_seeds=1, checkpoint_every=spec.checkpoint_every)
    with pytest.raises(InputError, match=r"was started with another seed \(0, not 5\);"):  # names what differs
        run_training(other, ctx, out, resume=True)
    (out / "metrics.jsonl").write_text('{"update": 0, "loss')  # cut mid-line
    with pytest.raises(InputError, match="is not a training run's metrics") as damaged:
        run_training(spec, ctx, out, resume=True)
    assert str(out / "metrics.jsonl") in damaged.value.one_line()


def test_a_damaged_training_checkpoint_is_one_error_not_a_traceback(run, spec, ctx, tmp_path, capfd):
    """A training state that cannot be restored into this trainer's shapes (cut files, or a run of
    an older evagate) is a CheckpointError naming the checkpoint, and nothing is overwritten."""
    from evagate.errors import CheckpointError

    out = tmp_path / "damaged"
    run_training(spec, ctx, out, stop_after=2)
    data = out / "checkpoint" / "state" / "ocdbt.process_0" / "d"
    for cut_data_only in (True, False):  # the arrays' data files alone, or every file of the state
        files = data.iterdir() if cut_data_only else (out / "checkpoint" / "state").rglob("*")
        for path in [path for path in files if path.is_file() and path.stat().st_size > 128]:
            path.write_bytes(path.read_bytes()[: 100 if cut_data_only else 16])
        before = {path: path.read_bytes() for path in (out / "checkpoint").rglob("*") if path.is_file()}
        capfd.readouterr()
        with pytest.raises(CheckpointError, match="cannot resume") as error:
            run_training(spec, ctx, out, resume=True)
        assert str(out / "checkpoint") in error.value.one_line()
        assert "Traceback" not in capfd.readouterr().err
        assert {path: path.read_bytes() for path in (out / "checkpoint").rglob("*") if path.is_file()} == before


def test_the_update_compiles_before_the_freed_memory_is_released_and_never_after(spec, ctx, tmp_path, monkeypatch):
    """The update is compiled ahead of the first update and the heap trimmed then, once a run, so
    the compiler's freed memory is not held beside the update's buffers; nothing compiles the
    update again after the trim."""
    import logging

    import evagate.train.driver as driver

    events = []

    class Compiles(logging.Handler):
        def emit(self, record):
            if record.getMessage().startswith("Finished XLA compilation of jit(update)"):
                events.append("compiled")

    monkeypatch.setattr(driver, "release_freed_heap", lambda: events.append("released") or True)
    handler, jax_logger = Compiles(), logging.getLogger("jax")
    jax_logger.addHandler(handler)
    own = replace(spec, config=replace(spec.config, predictor_layers=1))  # a program of its own, compiled here
    try:
        with jax.log_compiles(True):
            run_training(own, ctx, tmp_path / "released", stop_after=3, on_progress=lambda *_: events.append("chunk"))
    finally:
        jax_logger.removeHandler(handler)
    assert events[:2] == ["compiled", "released"] and events[2:] == ["chunk"] * (len(events) - 2), events


def test_resume_after_the_gate_was_retuned(run, spec, ctx, tmp_path):
    """The same suite with another threshold (another suite hash, the same protocol) resumes."""
    import shutil

    suite_dir = tmp_path / "suite"
    suite_dir.mkdir()
    shutil.copy(ROOT / "suites" / "breakout.states.npz", suite_dir)
    text = SUITE.read_text()
    (suite_dir / "breakout.yaml").write_text(text.replace("threshold: 0.71", "threshold: 1.5"))
    retuned = SuiteContext.build(load_suite(suite_dir / "breakout.yaml"))
    assert retuned.loaded.sha256 != ctx.loaded.sha256 and retuned.loaded.protocol_sha256 == ctx.loaded.protocol_sha256
    out = tmp_path / "retuned"
    run_training(spec, ctx, out, stop_after=20)
    [bundle] = run_training(spec, retuned, out, resume=True)
    assert load_bundle(bundle).metadata.suite.sha256 == retuned.loaded.sha256  # the bundle names the suite it ended on


def test_trained_pair_gates_with_its_own_predictor(run, cli, tmp_path):
    """The bundle's own predictor and in-run calibration: no basis for certifying a policy under
    the suite's lower-bound rule (FAIL, whatever the threshold); a suite that opts in to in-run
    calibration (with the t bound its few snapshots support) gates it, and the verdict flips with
    the threshold."""
    _, bundles, _ = run
    own = pinned(bundles[0])
    unpinned = suite_variant(tmp_path, SUITE, predictor=None)
    refused = cli(
        "assess", bundles[0], "--suite", unpinned, *own, "--threshold", "-100", "--json", tmp_path / "no.json"
    )
    assert refused.exit_code == 1 and "no basis for certifying another policy" in refused.stdout
    opted = suite_variant(tmp_path, SUITE, predictor=None, accept_calibration=["in-run"], zeta_bound="student-t")
    out = tmp_path / "r.json"
    low = cli("assess", bundles[0], "--suite", opted, *own, "--threshold", "-100", "--json", out)
    assert low.exit_code == 0, low.output
    report = json.loads(out.read_text())
    assert report["estimate"]["provenance"] == "in-run" and report["estimate"]["calibration_policies"] >= 8
    assert report["estimate"]["independent_queries"]  # training stores J_hat on an independent query draw
    assert report["in_distribution"]["ok"]
    high = cli("assess", bundles[0], "--suite", opted, *own, "--threshold", "100")
    assert high.exit_code == 1, high.output


def test_frozen_predictor_stays_fixed_and_gives_feedback_from_the_start(run, spec, ctx, tmp_path):
    """--predictor frozen:BUNDLE (the paper's Fig. 2 setting): the pre-trained predictor's
    parameters come out of training unchanged, and the penalty is active from update 0."""
    from dataclasses import replace

    _, bundles, _ = run
    config = replace(spec.config, co_learn=False, total_timesteps=32 * 32 * 20)
    frozen_spec = TrainSpec(config=config, seed=3, num_seeds=1, checkpoint_every=20, frozen_predictor=bundles[0])
    out = tmp_path / "frozen"
    [bundle_path] = run_training(frozen_spec, ctx, out)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["penalty_active"] == 1.0 and rows[0]["predictor_active"] == 0.0
    before, after = load_bundle(bundles[0]), load_bundle(bundle_path)
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(before.predictor_params), leaves(after.predictor_params), strict=True):
        np.testing.assert_array_equal(x, y)


def test_seeds_and_betas_vmapped_in_one_job_each_reproduce_their_lone_run(tmp_path):
    """`--seeds 2 --beta 0,0.01`: four cells (beta x seed) trained together. The (0.01, seed 1) cell
    gives seed 1 trained alone at 0.01: the same episodes and losses, past the warm-up into the
    penalty; the two seeds differ; the beta = 0 cells never apply the penalty (standard A2C); each
    cell gets its own bundle (with its own beta in the metadata) and the summary a row per beta."""
    ctx = SuiteContext.build(load_suite(GRIDWORLD_SUITE))
    config = config_for_suite(ctx, **SEEDS_CONFIG)
    alone = TrainSpec(config=config, seed=1, num_seeds=1, checkpoint_every=12)
    sweep = replace(alone, seed=0, num_seeds=2, betas=(0.0, 0.01))
    run_training(alone, ctx, tmp_path / "alone")
    bundles = run_training(sweep, ctx, tmp_path / "sweep")
    assert [str(p.relative_to(tmp_path / "sweep")) for p in bundles] == [
        "beta0/seed-0.ckpt",
        "beta0/seed-1.ckpt",
        "beta0.01/seed-0.ckpt",
        "beta0.01/seed-1.ckpt",
    ]
    rows = [json.loads(line) for line in (tmp_path / "sweep" / "metrics.jsonl").read_text().splitlines()]
    lone = [json.loads(line) for line in (tmp_path / "alone" / "metrics.jsonl").read_text().splitlines()]
    cell = {(b, s): [r for r in rows if r["beta"] == b and r["seed"] == s] for b in (0.0, 0.01) for s in (0, 1)}
    assert len(cell[(0.01, 1)]) == len(lone) == 12
    assert [r["episodic_return"] for r in cell[(0.01, 1)]] == [r["episodic_return"] for r in lone]
    np.testing.assert_allclose([r["loss"] for r in cell[(0.01, 1)]], [r["loss"] for r in lone], rtol=1e-4, atol=1e-6)
    assert any(r["penalty_active"] for r in cell[(0.01, 1)])
    assert [r["episodic_return"] for r in cell[(0.01, 0)]] != [r["episodic_return"] for r in cell[(0.01, 1)]]
    for seed in (0, 1):
        assert not any(r["penalty_active"] for r in cell[(0.0, seed)])
        assert all(r["penalty"] == 0.0 for r in cell[(0.0, seed)])
    # The penalty moved the policy: the same seed's weights differ between the two betas (its
    # gridworld episodes may not, in 12 updates).
    unpenalized, penalized = (
        load_bundle(tmp_path / "sweep" / b / "seed-1.ckpt").policy_params for b in ("beta0", "beta0.01")
    )
    gap = max(
        float(np.abs(np.asarray(a) - np.asarray(b)).max())
        for a, b in zip(jax.tree_util.tree_leaves(unpenalized), jax.tree_util.tree_leaves(penalized), strict=True)
    )
    assert gap > 1e-4, gap  # measured: 4.6e-3
    assert [load_bundle(p).metadata.training["config"]["beta"] for p in bundles] == [0.0, 0.0, 0.01, 0.01]
    summary = (tmp_path / "sweep" / "summary.md").read_text()
    assert "| 0 | 2 |" in summary and "| 0.01 | 2 |" in summary
    with pytest.raises(ValueError, match="largest beta"):
        run_training(replace(sweep, betas=(0.0, 0.1)), ctx, tmp_path / "inconsistent")
