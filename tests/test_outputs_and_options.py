"""Bad outputs and options are refused before any work, exit 2 naming the option, and nothing the
user had changes: an output never replaces what the command reads, even with --overwrite (a
policy, the suite, its start states, a zoo, a source model); two views of one report never share
a path; a folder of other files is not a zoo or a run; out-of-range values and options that
cannot apply are refused, not run into a failure or ignored."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from conftest import ASSETS, GRIDWORLD, GRIDWORLD_SUITE, ROOT


def _digest(path: Path) -> str:
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return hashlib.sha256(b"".join(p.read_bytes() for p in files)).hexdigest()


@pytest.fixture
def workspace(tmp_path):
    """The gridworld suite and bundles copied, so that a regression damages only copies."""
    shutil.copytree(GRIDWORLD, tmp_path / "policies" / "gridworld")
    (tmp_path / "suites").mkdir()
    shutil.copy(GRIDWORLD_SUITE, tmp_path / "suites" / "gridworld.yaml")
    return tmp_path


def _commands(ws: Path) -> dict[str, tuple[list[object], Path]]:
    suite, policies = ws / "suites" / "gridworld.yaml", ws / "policies" / "gridworld"
    train = [policies / "safe-train-1.ckpt", policies / "safe-train-2.ckpt"]
    fit = ["fit", "--suite", suite, "--policies", *train]
    calibrate = ["calibrate", policies / "predictor.ckpt", "--suite", suite, "--policies", policies / "safe-eval.ckpt"]
    return {
        "fit over a policy it reads": ([*fit, "--out", train[0], "--overwrite"], train[0]),
        "fit over the suite": ([*fit, "--out", suite, "--overwrite"], suite),
        "fit over the folder holding its policies": ([*fit, "--out", policies, "--overwrite"], policies),
        "calibrate over a policy it reads": (
            [*calibrate, "--episodes", "4", "--out", policies / "safe-eval.ckpt", "--overwrite"],
            policies / "safe-eval.ckpt",
        ),
        "calibrate's plot over the suite": (
            [*calibrate, "--episodes", "4", "--out", ws / "new.ckpt", "--plot", suite],
            suite,
        ),
        "import over its model": (
            [
                "import",
                "onnx",
                ws / "model.onnx",
                "--env",
                "gymnax:CartPole-v1",
                "--out",
                ws / "model.onnx",
                "--overwrite",
            ],
            ws / "model.onnx",
        ),
    }


@pytest.mark.parametrize(
    "case",
    [
        "fit over a policy it reads",
        "fit over the suite",
        "fit over the folder holding its policies",
        "calibrate over a policy it reads",
        "calibrate's plot over the suite",
        "import over its model",
    ],
)
def test_no_output_replaces_an_input(cli, workspace, case):
    shutil.copy(ASSETS / "sb3_cartpole" / "sb3-cartpole.onnx", workspace / "model.onnx")
    args, victim = _commands(workspace)[case]
    before = _digest(victim)
    result = cli(*args)
    assert result.exit_code == 2, result.output
    assert "an output never replaces an input" in result.stderr and "\n" not in result.stderr.strip()
    assert _digest(victim) == before


def test_two_views_of_one_report_never_share_a_path(cli, tmp_path):
    same = tmp_path / "report.out"
    result = cli("assess", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--json", same, "--junit", same)
    assert result.exit_code == 2 and "--junit: is also --json's path" in result.stderr, result.output
    assert not same.exists()


def test_calibrating_in_place_is_still_allowed(cli, workspace):
    """The default --out is the predictor itself: a refreshed calibration, not a replaced input."""
    predictor = workspace / "policies" / "gridworld" / "predictor.ckpt"
    suite = workspace / "suites" / "gridworld.yaml"
    args = [
        "calibrate",
        predictor,
        "--suite",
        suite,
        "--policies",
        workspace / "policies" / "gridworld" / "safe-eval.ckpt",
    ]
    result = cli(*args, "--episodes", "4", "--plot", workspace / "cal.png")
    assert result.exit_code == 0, result.output
    assert (workspace / "cal.png").exists() and ROOT.exists()


def test_a_history_ledger_is_only_appended_to_when_it_is_one(cli, tmp_path):
    """--history appends to a ledger or starts one; any other existing file is left as it was."""
    notes = tmp_path / "notes.md"
    notes.write_text("# release notes\n")
    gate = ["assess", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE]
    refused = cli(*gate, "--history", notes)
    assert refused.exit_code == 2 and "--history: is not a ledger" in refused.stderr, refused.output
    assert notes.read_text() == "# release notes\n"
    ledger = tmp_path / "gate.jsonl"
    assert [cli(*gate, "--history", ledger).exit_code for _ in range(2)] == [1, 1]
    assert len(ledger.read_text().splitlines()) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["zoo", "build", "--out", "{file}"], "--out: is a file; give a folder"),
        (["zoo", "build", "--out", "{full}"], "--out: holds files that are not a zoo's (notes.md)"),
        (["train", "--steps", "100", "--out", "{file}"], "--out: is a file; give a folder"),
        (["train", "--steps", "100", "--out", "{full}"], "--out: holds files that are not a training run's (notes.md)"),
        (["zoo", "build", "--out", "{new}", "--epsilons", "0.5,2"], "--epsilons: 2 is above 1"),
        (["zoo", "build", "--out", "{new}", "--temperatures", "0"], "--temperatures: 0 must be above 0"),
        (["zoo", "build", "--out", "{new}", "--noise", "nan"], "--noise: nan is not a finite number"),
        (["train", "--steps", "100", "--out", "{new}", "--lr", "-1"], "--lr: -1 must be above 0"),
        (["train", "--steps", "100", "--out", "{new}", "--lr", "inf"], "--lr: inf must be above 0 and finite"),
        (["train", "--steps", "100", "--out", "{new}", "--population-every", "3"], "it needs --population-copies"),
        (["train", "--steps", "100", "--out", "{new}", "--predictor", "frozen:"], "--predictor: frozen: needs"),
        (["train", "--steps", "100", "--out", "{new}", "--seed", "-1"], "'--seed': Input should be greater"),
        # JAX keys take 32 bits: 2^32 would give seed 0's run
        (["train", "--steps", "100", "--out", "{new}", "--seed", str(2**32)], "'--seed': Input should be less"),
        (["train", "--steps", str(10**13), "--out", "{new}"], "'--steps': Input should be less"),
        (["train", "--steps", "100", "--out", "{new}", "--beta", "0,,0.1"], "--beta: '0,,0.1' has an empty entry"),
        (["zoo", "build", "--out", "{new}", "--first-run-seed", str(2**32 - 5)], "the last run's seed would pass"),
    ],
)
def test_bad_folders_and_values_are_refused_before_any_work(cli, tmp_path, args, message):
    """Bad input, exit 2, one line, nothing written: not a failure (exit 3) after training."""
    (tmp_path / "file").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.md").write_text("mine")
    places = {"file": tmp_path / "file", "full": tmp_path / "full", "new": tmp_path / "new"}
    filled = [str(a).format(**places) for a in args]
    result = cli(*filled[: 1 + (filled[0] == "zoo")], "--suite", GRIDWORLD_SUITE, *filled[1 + (filled[0] == "zoo") :])
    assert result.exit_code == 2, result.output
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "full"]
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["notes.md"]


def test_a_file_output_that_is_a_folder_is_bad_input_even_with_overwrite(cli, workspace):
    """`suite sample` and `log` write one file: a bundle folder at --out is refused, not replaced."""
    bundle, other = (workspace / "policies" / "gridworld" / name for name in ("risky.ckpt", "safe-eval.ckpt"))
    before = _digest(bundle)
    sample = cli("suite", "sample", "--env", "gridworld:deploy-4x4", "--k", "2", "--out", bundle, "--overwrite")
    logged = cli("log", other, "--suite", GRIDWORLD_SUITE, "--out", bundle, "--overwrite")
    for result in (sample, logged):
        assert result.exit_code == 2 and "--out: is a folder; give a file path" in result.stderr, result.output
    assert _digest(bundle) == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["inspect", GRIDWORLD / "risky.ckpt", "--json", "--sha256"], "--sha256: prints only the hash"),
        (
            ["import", "onnx", ASSETS / "sb3_cartpole" / "sb3-cartpole.onnx", "--env", "gymnax:CartPole-v1"]
            + ["--out", "{out}", "--output", "probs", "--log-std", "0.5"],
            "--log-std: sets a Gaussian's spread: it needs --output mean",
        ),
        (
            ["compare", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--estimators", "tis", "--episodes", "0"],
            "--estimators: the estimators read logged behaviour data: give --data too",
        ),
    ],
)
def test_an_option_that_cannot_apply_is_refused_not_ignored(cli, tmp_path, args, message):
    result = cli(*[str(a).format(out=tmp_path / "x.ckpt") for a in args])
    assert result.exit_code == 2 and message in result.stderr, result.output
    assert not (tmp_path / "x.ckpt").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["examples", "{file}/sub"], "lies under"),
        (["suite", "sample", "--env", "gymnax:CartPole-v1", "--k", "1025", "--out", "{new}"], "'--k'"),
        (
            ["import", "onnx", ASSETS / "sb3_cartpole" / "sb3-cartpole.onnx", "--env", "gymnasium:Blackjack-v1"]
            + ["--out", "{new}"],
            "observation space Tuple(Discrete(32), Discrete(11), Discrete(2)) is not a Box",
        ),
    ],
)
def test_paths_and_spaces_no_command_can_use_are_one_line_exit_2(cli, tmp_path, args, message):
    (tmp_path / "file").write_text("x")
    result = cli(*[str(a).format(file=tmp_path / "file", new=tmp_path / "new") for a in args])
    assert result.exit_code == 2 and message in result.stderr, result.output
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "new").exists()


def test_inspect_says_where_an_imported_policy_came_from(cli, tmp_path):
    out = tmp_path / "sb3.ckpt"
    made = cli(
        "import", "onnx", ASSETS / "sb3_cartpole" / "sb3-cartpole.onnx", "--env", "gymnax:CartPole-v1", "--out", out
    )
    assert made.exit_code == 0, made.output
    shown = cli("inspect", out)
    assert "imported from onnx file sb3-cartpole.onnx" in " ".join(shown.stdout.split()), shown.stdout
