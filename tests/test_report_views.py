"""What `assess` does with the paths of its views (`--json`, `--junit`, `--markdown`, `--report-dir`,
`--history`, `$GITHUB_STEP_SUMMARY`) when they are odd, unwritable or already hold something:
refused up front as bad input naming the path, or written so that nothing the user had is lost
and no view is left holding an earlier run's verdict (docs/contracts.md, "Report views")."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import yaml

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, ROOT
from evagate.report.format import compared
from evagate.suite import load_suite

SAFE, RISKY = GRIDWORLD / "safe-eval.ckpt", GRIDWORLD / "risky.ckpt"


def _assess(cli, *candidates, options=()):
    return cli("assess", *candidates, "--suite", GRIDWORLD_SUITE, *options)


def _one_error_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


def test_a_path_that_is_not_utf8_is_bad_input_and_the_error_record_still_parses(cli, tmp_path):
    odd = tmp_path / "bad\udcff.ckpt"  # the byte 0xff, as Python carries a name that is not UTF-8
    shutil.copytree(RISKY, odd)
    record = tmp_path / "gate.json"
    result = _assess(cli, odd, options=("--json", record))
    assert result.exit_code == 2 and "is not valid UTF-8" in _one_error_line(result)
    assert "bad\\udcff.ckpt" in json.loads(record.read_text())["errors"][0]  # shown escaped
    suite = tmp_path / "s\udcff.yaml"
    suite.write_bytes(GRIDWORLD_SUITE.read_bytes())
    result = cli("assess", RISKY, "--suite", suite, "--markdown", tmp_path / "s.md", "--junit", tmp_path / "s.xml")
    assert result.exit_code == 2 and "--suite: is not valid UTF-8" in _one_error_line(result)
    assert not (tmp_path / "s.xml").exists() and not (tmp_path / "s.md").exists()


def test_long_names_fit_until_the_file_system_refuses_them(cli, tmp_path):
    """A 250-byte view name is written (its temporary sibling must fit in 255 bytes too); a longer
    one, and an input path the system cannot look up, are bad input before the gate runs."""
    fits = tmp_path / ("N" * 245 + ".json")
    assert _assess(cli, RISKY, options=("--json", fits)).exit_code == 1
    assert json.loads(fits.read_text())["verdict"] == "FAIL"
    assert sorted(os.listdir(tmp_path)) == [fits.name]  # no temporary sibling left behind
    too_long = _assess(cli, RISKY, options=("--json", tmp_path / ("N" * 300 + ".json")))
    assert too_long.exit_code == 2 and "--json: holds a name of 305 bytes" in _one_error_line(too_long)
    missing = _assess(cli, tmp_path / ("C" * 300 + ".ckpt"))
    assert missing.exit_code == 2 and "CHECKPOINT: holds a name of 305 bytes" in _one_error_line(missing)
    baseline = _assess(cli, RISKY, options=("--baseline", tmp_path / ("B" * 300 + ".ckpt")))
    assert baseline.exit_code == 2 and "--baseline" in _one_error_line(baseline)
    deep = tmp_path.joinpath(*["D" * 250] * 17)  # each name fits, the whole path does not
    for option, path in (("--json", deep / "x.json"), ("--report-dir", deep), ("--history", deep / "h.jsonl")):
        result = _assess(cli, RISKY, options=(option, path))
        assert result.exit_code == 2 and f"{option}: is " in _one_error_line(result), result.output
        assert "bytes long; a path has fewer than 4096" in result.stderr


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_a_folder_that_refuses_files_is_found_before_the_gate_runs(cli, tmp_path):
    record = tmp_path / "gate.json"
    result = _assess(cli, RISKY, options=("--json", record, "--junit", "/proc/gate.xml"))
    assert result.exit_code == 2 and "/proc/gate.xml: --junit: cannot be written here" in _one_error_line(result)
    assert not record.exists()  # refused before any view is written or armed


def test_a_ledger_without_a_final_newline_keeps_its_records(cli, tmp_path):
    ledger = tmp_path / "gate.jsonl"
    assert _assess(cli, SAFE, options=("--history", ledger)).exit_code == 0
    ledger.write_text(ledger.read_text().rstrip("\n"))  # as an editor may save it
    assert _assess(cli, RISKY, SAFE, options=("--history", ledger)).exit_code == 1
    assert [json.loads(line)["kind"] for line in ledger.read_text().splitlines()] == ["assess", "assess-batch"]
    shown = cli("report", "history", ledger)
    assert shown.exit_code == 0 and "2 gate runs, 3 candidates gated" in shown.stdout
    folder = cli("report", "history", tmp_path)
    assert folder.exit_code == 2 and "is a folder" in _one_error_line(folder)


def test_the_step_summary_is_an_output_checked_like_the_others(cli, tmp_path, monkeypatch):
    suite = tmp_path / "gridworld.yaml"
    text = GRIDWORLD_SUITE.read_text().replace("path: ../policies", f"path: {ROOT / 'policies'}")
    suite.write_text(text)
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(suite))
    result = cli("assess", RISKY, "--suite", suite)
    assert result.exit_code == 2 and "$GITHUB_STEP_SUMMARY: would replace" in _one_error_line(result)
    assert suite.read_text() == text
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(tmp_path))
    result = cli("assess", RISKY, "--suite", suite)
    assert result.exit_code == 2 and "is a folder" in _one_error_line(result)
    # `--markdown "$GITHUB_STEP_SUMMARY"` writes the summary once, not twice.
    summary = tmp_path / "summary.md"
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(summary))
    assert cli("assess", RISKY, "--suite", suite, "--markdown", summary).exit_code == 1
    assert summary.read_text().count("### ") == 1


def test_a_report_folder_holds_this_run_alone(cli, tmp_path):
    folder, markdown = tmp_path / "reports", tmp_path / "gate.md"
    views = ("--report-dir", folder, "--markdown", markdown)
    assert _assess(cli, SAFE, RISKY, options=views).exit_code == 1
    assert sorted(os.listdir(folder)) == ["risky.json", "safe-eval.json", "summary.md"]
    assert _assess(cli, SAFE, options=views).exit_code == 0  # one candidate now: the other's FAIL goes
    assert sorted(os.listdir(folder)) == ["safe-eval.json", "summary.md"]
    assert "PASS" in (folder / "summary.md").read_text()
    stopped = _assess(cli, SAFE, tmp_path / "missing.ckpt", options=views)
    assert stopped.exit_code == 2
    # No view keeps the earlier run's PASS: the folder and the Markdown say the run stopped.
    assert sorted(os.listdir(folder)) == ["summary.md"]
    for summary in (folder / "summary.md", markdown):
        text = summary.read_text()
        assert text.startswith("### ⚠️ ERROR (exit 2)") and "missing.ckpt: no such checkpoint" in text
    assert not [name for name in os.listdir(tmp_path) if name.startswith(".")]  # no staging left


def test_a_report_folder_is_rewritten_in_place_and_keeps_what_is_not_its_own(cli, tmp_path):
    """The folder itself stays (it may be a mount point, as a container's artifact folder is);
    another view of the run, or a record of another command, inside it is refused, not deleted."""
    folder = tmp_path / "reports"
    assert _assess(cli, SAFE, RISKY, options=("--report-dir", folder)).exit_code == 1
    inode = folder.stat().st_ino
    assert _assess(cli, SAFE, options=("--report-dir", folder)).exit_code == 0
    assert folder.stat().st_ino == inode and sorted(os.listdir(folder)) == ["safe-eval.json", "summary.md"]
    inside = _assess(cli, SAFE, options=("--report-dir", folder, "--json", folder / "all.json"))
    assert inside.exit_code == 2 and "--json: is inside --report-dir" in _one_error_line(inside)
    assert sorted(os.listdir(folder)) == ["safe-eval.json", "summary.md"]
    verified = cli("verify", SAFE, "--suite", GRIDWORLD_SUITE, "--episodes", "2", "--json", folder / "truth.json")
    assert verified.exit_code == 0, verified.output
    refused = _assess(cli, SAFE, options=("--report-dir", folder))
    assert refused.exit_code == 2 and "(truth.json)" in _one_error_line(refused)
    assert (folder / "truth.json").is_file()


def test_a_report_folder_that_is_not_one_is_refused_and_a_refused_run_makes_none(cli, tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("mine\n")
    result = _assess(cli, SAFE, options=("--report-dir", notes))
    assert result.exit_code == 2 and "holds files that are not candidates' gate reports (todo.txt)" in _one_error_line(
        result
    )
    assert (notes / "todo.txt").read_text() == "mine\n"
    fresh = tmp_path / "fresh" / "reports"
    refused = _assess(cli, SAFE, options=("--report-dir", fresh, "--json", tmp_path / "absent" / "x.json"))
    assert refused.exit_code == 2 and not (tmp_path / "fresh").exists()
    dash = _assess(cli, SAFE, options=("--report-dir", "-"))
    assert dash.exit_code == 2 and "not stdout" in _one_error_line(dash) and not Path("-").exists()
    copy = tmp_path / "other" / "safe-eval.ckpt"
    shutil.copytree(SAFE, copy)
    shared = _assess(cli, SAFE, copy, options=("--report-dir", tmp_path / "r"))
    line = _one_error_line(shared)
    assert shared.exit_code == 2 and str(copy) in line and "safe-eval.json" in line


def test_a_candidate_named_by_its_folder_gets_a_named_report(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(RISKY)
    folder = tmp_path / "reports"
    assert cli("assess", ".", "--suite", GRIDWORLD_SUITE, "--report-dir", folder).exit_code == 1
    assert sorted(os.listdir(folder)) == ["risky.json", "summary.md"]


def test_the_protocol_hash_does_not_depend_on_how_the_start_states_are_reached(tmp_path):
    shipped = ROOT / "suites" / "cartpole.yaml"
    data = yaml.safe_load(shipped.read_text())
    data["assessment"]["start_states"] = str(ROOT / "suites" / data["assessment"]["start_states"])
    moved = tmp_path / "cartpole.yaml"
    moved.write_text(yaml.safe_dump(data))
    original, absolute = load_suite(shipped), load_suite(moved)
    assert absolute.protocol_sha256 == original.protocol_sha256  # the pinned predictor still fits it
    assert absolute.sha256 != original.sha256  # the file itself is another one
    other = tmp_path / "cartpole.states.npz"
    other.write_bytes((ROOT / "suites" / "cartpole-designed.states.npz").read_bytes())
    data["assessment"]["start_states"] = str(other)
    moved.write_text(yaml.safe_dump(data))
    assert load_suite(moved).protocol_sha256 != original.protocol_sha256  # other states, same name


def test_a_plot_is_a_png_path(cli, tmp_path):
    ledger = tmp_path / "gate.jsonl"
    assert _assess(cli, SAFE, options=("--history", ledger)).exit_code == 0
    for plot, problem in ((tmp_path / "h.pdf", "is not a .png file name"), ("-", "cannot go to stdout")):
        result = cli("report", "history", ledger, "--plot", plot)
        assert result.exit_code == 2 and problem in _one_error_line(result)
    calibrated = cli(
        "calibrate", PREDICTOR, "--suite", GRIDWORLD_SUITE, "--out", tmp_path / "p.ckpt", "--plot", tmp_path / "c.jpg"
    )
    assert calibrated.exit_code == 2 and "is not a .png file name" in _one_error_line(calibrated)


def test_a_comparison_never_prints_one_number_on_both_sides():
    assert compared(1.0, 0.9999999) == ("1", "0.9999999")
    assert compared(0.5, 0.25) == ("0.5", "0.25")
    assert compared(2.0, 2.0) == ("2", "2")
    assert compared(1.0 + 1e-15, 1.0)[0] != compared(1.0 + 1e-15, 1.0)[1]
