"""Writes that cannot lose data: a bundle replaced in place is whole at every step of the swap,
and a second writer of the same bundle is refused while the first holds it."""

from __future__ import annotations

import shutil

import pytest

import evagate.runtime.atomic as atomic_module
from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, suite_variant
from evagate.bundle import bundle_write_lock, load_bundle, save_bundle, with_calibration


class Killed(BaseException):
    """Stands for the process dying at that point (not an Exception: nothing may catch it)."""


def _refreshed(bundle):
    record = {**bundle.metadata.calibration, "note": "refreshed"}
    return with_calibration(bundle.metadata, record)


@pytest.mark.parametrize("step", ["before the swap", "after the swap", "while removing the old bundle"])
def test_a_save_killed_at_any_step_leaves_a_whole_bundle_at_the_path(tmp_path, monkeypatch, step):
    path = tmp_path / "predictor.ckpt"
    shutil.copytree(PREDICTOR, path)
    old = load_bundle(path)
    real_exchange, real_rmtree = atomic_module.exchange, shutil.rmtree

    def exchange(a, b):
        if step == "before the swap":
            raise Killed
        swapped = real_exchange(a, b)
        assert swapped, "renameat2(RENAME_EXCHANGE) is available on this Linux"
        if step == "after the swap":
            raise Killed
        return swapped

    def rmtree(target, *args, **kwargs):
        if step == "while removing the old bundle" and ".tmp-" in str(target) and "orbax" not in str(target):
            raise Killed
        return real_rmtree(target, *args, **kwargs)

    monkeypatch.setattr(atomic_module, "exchange", exchange)
    monkeypatch.setattr(shutil, "rmtree", rmtree)
    with pytest.raises(Killed):
        save_bundle(path, _refreshed(old), predictor_params=old.predictor_params, overwrite=True)
    monkeypatch.undo()
    after = load_bundle(path)  # whole, and verified against its hashes
    expected_note = old.metadata.calibration["note"] if step == "before the swap" else "refreshed"
    assert after.metadata.calibration["note"] == expected_note


def test_a_second_writer_of_a_bundle_is_refused_and_changes_nothing(cli, tmp_path):
    path = tmp_path / "predictor.ckpt"
    shutil.copytree(PREDICTOR, path)
    before = load_bundle(path).sha256
    suite = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    with bundle_write_lock(path):  # another calibrate holds it
        result = cli(
            "calibrate",
            path,
            "--suite",
            suite,
            "--policies",
            GRIDWORLD / "safe-eval.ckpt",
            GRIDWORLD / "risky.ckpt",
            "--episodes",
            "2",
            "--plot",
            tmp_path / "p.png",
        )
    assert result.exit_code == 2 and "being written by another evagate process" in result.stderr, result.output
    assert load_bundle(path).sha256 == before
    # Once it is released, the same command goes through, and clears what a killed calibrate of
    # this bundle left beside it (not what another bundle's writer is staging).
    mine, theirs = tmp_path / ".predictor.ckpt.tmp-0123abcd", tmp_path / ".other.ckpt.tmp-0123abcd"
    mine.mkdir()
    theirs.mkdir()
    done = cli(
        "calibrate",
        path,
        "--suite",
        suite,
        "--policies",
        GRIDWORLD / "safe-eval.ckpt",
        GRIDWORLD / "risky.ckpt",
        "--episodes",
        "2",
        "--plot",
        tmp_path / "p.png",
    )
    assert done.exit_code == 0, done.output
    assert load_bundle(path).sha256 != before
    assert not mine.exists() and theirs.exists()


def test_a_calibrate_whose_plot_cannot_be_written_leaves_the_bundle_as_it_was(cli, tmp_path, monkeypatch):
    """The plot is checked before any rollout and drawn before the bundle is written: a run that
    fails on it (exit 2 or 3) has not swapped the trusted predictor's calibration."""
    import evagate
    import evagate.report.plot as plot_module

    path = tmp_path / "predictor.ckpt"
    shutil.copytree(PREDICTOR, path)
    before = load_bundle(path).sha256
    suite = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None)
    policies = [GRIDWORLD / "safe-eval.ckpt", GRIDWORLD / "risky.ckpt"]
    # Its default path (beside the bundle) is a folder: refused before any rollout.
    (tmp_path / "predictor.calibration.png").mkdir()
    result = cli("calibrate", path, "--suite", suite, "--policies", *policies, "--episodes", "2")
    assert result.exit_code == 2 and "predictor.calibration.png: --plot: is a folder" in result.stderr, result.output
    assert load_bundle(path).sha256 == before

    # A plot that fails while it is drawn (a full disk): the bundle is not written either.
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plot_module, "save_figure", full_disk)
    with pytest.raises(OSError):
        evagate.calibrate(path, suite, policies=policies, episodes=2, plot=tmp_path / "p.png")
    assert load_bundle(path).sha256 == before and not list(tmp_path.glob(".p.png*"))
    monkeypatch.undo()
    done = evagate.calibrate(path, suite, policies=policies, episodes=2, plot=tmp_path / "p.png")
    assert load_bundle(path).sha256 != before and done.plot == tmp_path / "p.png" and done.plot.stat().st_size > 0
    assert not list(tmp_path.glob(".p.png*"))  # no staged plot left beside it


def test_a_calibration_too_small_for_the_suites_rule_is_written_with_a_warning(cli, tmp_path):
    """Two policies cannot bound zeta at level 0.96: the order statistic needs n with
    ceil((n + 1) * 0.96) <= n, first n = 24. Under the lower-bound rule every candidate would FAIL."""
    path = tmp_path / "predictor.ckpt"
    shutil.copytree(PREDICTOR, path)
    policies = [GRIDWORLD / "safe-eval.ckpt", GRIDWORLD / "risky.ckpt"]
    for rule, warned in (("lower-bound", True), ("point", False)):
        suite = suite_variant(tmp_path, GRIDWORLD_SUITE, predictor=None, rule=rule)
        out = tmp_path / rule / "p.ckpt"  # a folder that does not exist yet: made for the bundle and its plot
        done = cli(
            "--quiet", "calibrate", path, "--suite", suite, "--policies", *policies, "--episodes", "2", "--out", out
        )
        assert done.exit_code == 0 and (tmp_path / rule / "p.calibration.png").exists(), done.output
        warning = "needs at least 24 calibration policies; the predictor has 2): every candidate will FAIL"
        assert (warning in done.stderr) == warned, (rule, done.stderr)


def test_a_report_that_cannot_be_written_names_its_file_and_shows_no_verdict_first(cli, tmp_path, monkeypatch):
    """A full disk while `--json` is written: exit 3 naming the file, and the terminal never said
    `PASS (exit 0)` before it."""
    import errno

    real_mkstemp = atomic_module.tempfile.mkstemp

    def full_disk(*args, **kwargs):  # the checks before the run still find room for a probe file
        if kwargs.get("prefix", "").startswith(".evagate-probe-"):
            return real_mkstemp(*args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic_module.tempfile, "mkstemp", full_disk)
    report = tmp_path / "report.json"
    result = cli("assess", GRIDWORLD / "safe-eval.ckpt", "--suite", GRIDWORLD_SUITE, "--json", report)
    assert result.exit_code == 3, result.output
    assert (
        result.stderr.strip().splitlines()[-1]
        == f"evagate: error: {report}: could not be written: No space left on device"
    )
    assert "PASS" not in result.stdout and "FAIL" not in result.stdout, result.stdout
    assert not report.exists()


def test_save_bundle_still_refuses_to_replace_without_overwrite(tmp_path):
    old = load_bundle(PREDICTOR)
    path = save_bundle(tmp_path / "p.ckpt", old.metadata, predictor_params=old.predictor_params)
    from evagate.errors import CheckpointError

    with pytest.raises(CheckpointError, match="already exists"):
        save_bundle(path, old.metadata, predictor_params=old.predictor_params)


@pytest.mark.parametrize("what", ["a file", "a link to nothing"])
def test_a_bundle_saved_over_a_file_or_a_link_leaves_nothing_hidden_beside_it(tmp_path, what):
    import os

    path = tmp_path / "predictor.ckpt"
    if what == "a file":
        path.write_text("not a bundle\n")
    else:
        os.symlink(tmp_path / "nowhere", path)
    old = load_bundle(PREDICTOR)
    save_bundle(path, old.metadata, predictor_params=old.predictor_params, overwrite=True)
    assert load_bundle(path).sha256 == old.sha256
    assert sorted(os.listdir(tmp_path)) == ["predictor.ckpt"]


def test_of_two_writers_of_a_new_bundle_the_second_is_refused(tmp_path, monkeypatch):
    """Two runs writing the same new `--out` at once (two `fit`s): the one that finishes second is
    refused, not allowed to replace the first's bundle without --overwrite."""
    import evagate.bundle as bundle_module
    from evagate.errors import CheckpointError

    path = tmp_path / "predictor.ckpt"
    old = load_bundle(PREDICTOR)
    real_rename_new = bundle_module.rename_new

    def first_writer_finishes_meanwhile(staging, target):
        shutil.copytree(PREDICTOR, target)  # the other writer's bundle lands while this one writes
        return real_rename_new(staging, target)

    monkeypatch.setattr(bundle_module, "rename_new", first_writer_finishes_meanwhile)
    with pytest.raises(CheckpointError, match="already exists"):
        save_bundle(path, _refreshed(old), predictor_params=old.predictor_params)
    assert load_bundle(path).metadata.calibration["note"] == old.metadata.calibration["note"]  # the first's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["predictor.ckpt"]


@pytest.mark.parametrize(
    "interruption",
    [
        "raise KeyboardInterrupt  # as Ctrl-C raises it mid-gate",
        "os.kill(os.getpid(), signal.SIGTERM); time.sleep(30)  # a CI runner cancelling the job",
    ],
    ids=["ctrl-c", "sigterm"],
)
def test_an_interrupted_command_exits_3_with_a_record(tmp_path, interruption):
    import json
    import subprocess
    import sys

    from conftest import ROOT

    record = tmp_path / "gate.json"
    script = (
        "import os, signal, sys, time; from evagate.cli import common; import evagate.cli\n"
        f"def interrupted(*a, **k): {interruption}\n"
        "import evagate.api; evagate.api.assess_many = interrupted\n"
        "sys.argv = ['evagate', '--no-cache', *sys.argv[1:]]; common.main()\n"
    )
    args = ["assess", str(GRIDWORLD / "risky.ckpt"), "--suite", str(GRIDWORLD_SUITE), "--json", str(record)]
    done = subprocess.run([sys.executable, "-c", script, *args], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 3 and done.stderr.strip() == "evagate: error: interrupted", done.stderr
    assert json.loads(record.read_text())["errors"] == ["interrupted"]
