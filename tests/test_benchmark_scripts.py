"""The benchmark scripts' quick and ablation modes write under runs/ only: the committed results
and the shipped suites (whose start states the sim-to-real recipe remakes at full scale) stay as
they are; bad flags are usage errors (exit 2)."""

from __future__ import annotations

import shutil
import sys

import pytest
import yaml

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import continuous_control  # noqa: E402
import sim_to_real  # noqa: E402
import tabular_predictability  # noqa: E402


class FirstCommand(Exception):
    """Stops the script at its first evagate command."""


def test_a_quick_sim_to_real_run_samples_its_states_beside_copies_of_the_suites(tmp_path, monkeypatch):
    for name in ("cartpole.yaml", "cartpole-real.yaml"):
        (tmp_path / "suites").mkdir(exist_ok=True)
        shutil.copy(ROOT / "suites" / name, tmp_path / "suites" / name)
    monkeypatch.setattr(sim_to_real, "ROOT", tmp_path)
    commands = []

    def run(args, creates=None, log=None, check=True):
        commands.append(args)
        raise FirstCommand

    monkeypatch.setattr(sim_to_real, "run", run)
    monkeypatch.setattr(sys, "argv", ["sim_to_real.py", "--quick"])
    with pytest.raises(FirstCommand):
        sim_to_real.main()
    [sample] = commands
    states = sample[sample.index("--out") + 1]
    assert sample[:2] == ["suite", "sample"] and states == "runs/sim-to-real-quick/suites/cartpole.states.npz"
    for name in ("cartpole.yaml", "cartpole-real.yaml"):
        copy = yaml.safe_load((tmp_path / "runs" / "sim-to-real-quick" / "suites" / name).read_text())
        assert copy["assessment"]["start_states"] == "cartpole.states.npz" and "predictor" not in copy["gate"]
        assert (tmp_path / "suites" / name).read_bytes() == (ROOT / "suites" / name).read_bytes()


def test_a_tabular_run_at_other_settings_leaves_the_committed_results(tmp_path, monkeypatch):
    monkeypatch.setattr(tabular_predictability, "ROOT", tmp_path)
    monkeypatch.setattr(tabular_predictability, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(sys, "argv", ["tabular_predictability.py", "--trials", "2", "--steps", "1"])
    tabular_predictability.main()
    written = tmp_path / "runs" / "benchmarks" / "tabular-predictability"
    assert sorted(p.name for p in written.iterdir()) == [
        "tabular-predictability-trials2-steps1.md",
        "tabular-predictability-trials2-steps1.png",
    ]
    assert not (tmp_path / "results").exists()
    monkeypatch.setattr(sys, "argv", ["tabular_predictability.py", "--trials", "0"])
    with pytest.raises(SystemExit) as refused:
        tabular_predictability.main()
    assert refused.value.code == 2


@pytest.mark.parametrize("flags", [["--envs", "nope"], ["--set", "lr=abc"], ["--set", "bogus=1"], ["--seeds", "0"]])
def test_bad_continuous_control_flags_are_usage_errors(monkeypatch, capsys, flags):
    monkeypatch.setattr(continuous_control, "git_commit", lambda: "")
    monkeypatch.setattr(sys, "argv", ["continuous_control.py", "grid", *flags])
    with pytest.raises(SystemExit) as refused:
        continuous_control.main()
    assert refused.value.code == 2 and "error:" in capsys.readouterr().err


def test_a_quick_sim_to_real_run_passes_every_command_text_and_writes_its_table_under_runs(tmp_path, monkeypatch):
    """The whole recipe with each evagate command recorded, not run: every argument is text, every
    suite named is a copy under runs/, and the table goes to runs/."""
    import json
    import types

    for name in ("cartpole.yaml", "cartpole-real.yaml"):
        (tmp_path / "suites").mkdir(exist_ok=True)
        shutil.copy(ROOT / "suites" / name, tmp_path / "suites" / name)
    monkeypatch.setattr(sim_to_real, "ROOT", tmp_path)
    commands = []
    monkeypatch.setattr(sim_to_real, "run", lambda args, creates=None, log=None, check=True: commands.append(args))
    interval = {"lower": 1.0, "upper": 2.0}
    record = {
        "estimate": {"j_hat": 1.5, "lemma": interval, "conformal": interval},
        "verdict": "FAIL",
        "exit_code": 1,
        "criteria": [],
        "j_mc": 1.0,
        "j_mc_se": 0.1,
        "covered": True,
        "gate": {"threshold": 40.0, "rule": "lower-bound", "interval": "lemma-3.2"},
    }
    monkeypatch.setattr(sim_to_real, "report_of", lambda args, json_path: commands.append(args) or record)
    entry = {"value": 1.0, "predicted": 1.2}
    inspected = json.dumps({"calibration": {"policies": [entry]}})
    monkeypatch.setattr(
        sim_to_real, "subprocess", types.SimpleNamespace(run=lambda *a, **k: types.SimpleNamespace(stdout=inspected))
    )
    monkeypatch.setattr(sys, "argv", ["sim_to_real.py", "--quick"])
    sim_to_real.main()
    assert all(isinstance(arg, str) for args in commands for arg in args)
    suites = {args[args.index("--suite") + 1] for args in commands if "--suite" in args}
    assert suites == {f"runs/sim-to-real-quick/suites/{name}" for name in ("cartpole.yaml", "cartpole-real.yaml")}
    assert (tmp_path / "runs" / "sim-to-real-quick" / "sim-to-real.md").is_file()
