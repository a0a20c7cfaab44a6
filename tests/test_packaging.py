"""The wheel works outside the repository: built from a copy of the sources, installed into a
fresh virtual environment (its dependencies are the machine's, put on the path without running
their .pth files, so the checkout's editable install stays out), it prints its version, writes
the shipped examples and gates one."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import yaml

import evagate

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("evagate", "suites", "policies", "pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "LICENSE")


def run(*args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True, timeout=300)
    if check:
        assert done.returncode == 0, done.stderr[-2000:]
    return done


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    source = tmp_path_factory.mktemp("source")
    for name in SOURCES:
        origin = ROOT / name
        if origin.is_dir():
            shutil.copytree(origin, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(origin, source / name)
    dist = tmp_path_factory.mktemp("dist")
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", dist, source, cwd=source)
    (built,) = dist.glob("evagate-*.whl")
    return built


def test_the_wheel_declares_its_license_and_carries_the_examples(wheel):
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        metadata = archive.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert f"Version: {evagate.__version__}" in metadata
    assert "License-Expression: Apache-2.0" in metadata and "Requires-Dist: six" not in metadata
    assert any(n.endswith("licenses/LICENSE") for n in names)
    assert "evagate/_examples/suites/gridworld.yaml" in names
    assert "evagate/_examples/policies/gridworld/predictor.ckpt/metadata/metadata" in names
    assert "evagate/envs/specs.json" in names


@pytest.mark.slow
def test_a_fresh_environment_gates_the_shipped_example_outside_the_repository(wheel, tmp_path):
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path)
    python = venv / "bin" / "python"
    site = Path(
        run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path).stdout.strip()
    )
    # The dependencies, as a plain path entry: the checkout's editable finder (a .pth) does not run.
    (site / "machine-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(
        sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", wheel, cwd=tmp_path
    )
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    where = run(python, "-c", "import evagate; print(evagate.__file__)", cwd=outside).stdout.strip()
    assert Path(where).is_relative_to(venv) and not Path(where).is_relative_to(ROOT)
    evagate_bin = venv / "bin" / "evagate"
    assert run(evagate_bin, "--version", cwd=outside).stdout.strip() == f"evagate {evagate.__version__}"
    run(evagate_bin, "examples", ".", cwd=outside)
    assert (outside / "suites" / "gridworld.yaml").is_file() and (outside / "policies" / "minatar").is_dir()
    gated = run(
        evagate_bin,
        "assess",
        "policies/gridworld/safe-eval.ckpt",
        "--suite",
        "suites/gridworld.yaml",
        "--predictor",
        "policies/gridworld/predictor.ckpt",
        "--json",
        "-",
        cwd=outside,
    )
    record = json.loads(gated.stdout)  # --json - pipes into a JSON reader
    assert record["verdict"] == "PASS" and record["estimate"]["j_hat"] == pytest.approx(1.0, abs=1e-6)
    again = run(evagate_bin, "examples", ".", cwd=outside, check=False)
    assert again.returncode == 2 and "already has suites and policies" in again.stderr


def test_shell_completion_completes_commands_and_options_and_installs(tmp_path):
    script = Path(sys.executable).parent / "evagate"
    env = {"PATH": str(script.parent), "HOME": str(tmp_path), "SHELL": "/bin/bash"}

    def complete(words: str, index: int) -> list[str]:
        line = {"_EVAGATE_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": str(index)}
        done = subprocess.run([script], env=env | line, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    assert complete("evagate as", 1) == ["assess"]
    assert complete("evagate assess --ra", 2) == ["--rank"]
    assert "history" in complete("evagate report ", 2)
    installed = subprocess.run(
        [script, "--install-completion", "bash"], env=env, capture_output=True, text=True, timeout=60
    )
    assert installed.returncode == 0, installed.stderr
    assert "_EVAGATE_COMPLETE" in (tmp_path / ".bash_completions" / "evagate.sh").read_text()


def action_env(values: dict[str, str], temp: Path) -> dict[str, str]:
    """A step's `env:` with the GitHub expressions the Action uses resolved."""

    def resolve(text: str) -> str:
        text = text.replace("${{ runner.temp }}", str(temp)).replace("${{ runner.os }}", "Linux")
        return re.sub(r"\$\{\{ inputs\.([\w-]+) \}\}", lambda m: values[m.group(1)], text)

    return resolve


@pytest.mark.slow
def test_the_github_action_runs_its_steps_and_gates(wheel, tmp_path):
    action = yaml.safe_load((ROOT / "action.yml").read_text())
    assert action["runs"]["using"] == "composite"
    steps = action["runs"]["steps"]
    uses = {step["uses"].split("@")[0]: step for step in steps if "uses" in step}
    assert uses["actions/setup-python"]["with"]["cache"] == "pip"
    assert uses["actions/cache"]["with"]["path"] == "~/.cache/evagate"
    assert uses["actions/upload-artifact"]["if"] == "always()"
    assert uses["mikepenz/action-junit-report"]["if"] == "always()"
    for step in steps:  # inputs reach scripts as environment variables, never pasted into them
        assert "${{" not in step.get("run", "")

    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", venv, cwd=tmp_path)  # with pip: the install step runs it
    site = Path(
        run(
            venv / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path
        ).stdout.strip()
    )
    (site / "machine-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    grid = ROOT / "policies" / "gridworld"
    defaults = {name: str(spec.get("default", "")) for name, spec in action["inputs"].items()}

    def run_steps(installed: bool = False, **inputs: str) -> list[subprocess.CompletedProcess]:
        """The Action's script steps, in order; `installed`: the venv already holds the wheel, so
        the install step is left out."""
        values = defaults | {"evagate": str(wheel), "pip-args": "--no-deps --no-index -q"} | inputs
        resolve = action_env(values, tmp_path)
        outputs = tmp_path / "github-output"
        outputs.write_text("")
        done = []
        for step in steps:
            if "run" not in step or (installed and step["name"] == "install evagate"):
                continue
            env = {"PATH": f"{venv / 'bin'}:{os.environ['PATH']}", "HOME": str(tmp_path), "GITHUB_OUTPUT": str(outputs)}
            env |= {key: resolve(str(value)) for key, value in step.get("env", {}).items()}
            assert step["shell"] == "bash"
            done.append(
                subprocess.run(
                    ["bash", "--noprofile", "--norc", "-eo", "pipefail", "-c", step["run"]],
                    env=env,
                    cwd=tmp_path,
                    capture_output=True,
                    text=True,
                    timeout=300,
                )
            )
        return done

    install, gate = run_steps(
        candidate=f"{grid / 'risky.ckpt'} {grid / 'safe-eval.ckpt'}",
        suite=str(ROOT / "suites" / "gridworld.yaml"),
        rank="true",
    )
    assert install.returncode == 0 and f"evagate {evagate.__version__}" in install.stdout, install.stderr
    assert gate.returncode == 0, gate.stderr  # ranked: the safe policy ships
    reports = tmp_path / "evagate-report"
    batch = json.loads((reports / "gate.json").read_text())
    assert (
        batch["kind"] == "assess-batch" and Path(batch["candidates"][0]["checkpoint"]["path"]).name == "safe-eval.ckpt"
    )
    assert "verdict=PASS" in (tmp_path / "github-output").read_text()
    assert (reports / "gate.xml").read_text().count("<testsuite ") == 2 and (reports / "gate.md").is_file()

    [failed] = run_steps(
        installed=True, candidate=str(grid / "risky.ckpt"), suite=str(ROOT / "suites" / "gridworld.yaml")
    )
    assert failed.returncode == 1  # the job fails on FAIL
    assert "verdict=FAIL" in (tmp_path / "github-output").read_text()
    assert json.loads((reports / "gate.json").read_text())["verdict"] == "FAIL"

    [stopped] = run_steps(
        installed=True, candidate=str(tmp_path / "missing.ckpt"), suite=str(ROOT / "suites" / "gridworld.yaml")
    )
    assert stopped.returncode == 2 and "no such checkpoint" in stopped.stderr
    assert "verdict=\n" in (tmp_path / "github-output").read_text()  # not the previous run's FAIL
    error = json.loads((reports / "gate.json").read_text())  # the job's record says why
    assert error["kind"] == "error" and "missing.ckpt: no such checkpoint" in error["errors"][0]

    # Candidates on separate lines are all gated (risky FAILs, though safe-eval comes first), an
    # empty seed is left out, and an entry that looks like an option is a path, never an option.
    [both] = run_steps(
        installed=True,
        candidate=f"{grid / 'safe-eval.ckpt'}\n{grid / 'risky.ckpt'}\n",
        suite=str(ROOT / "suites" / "gridworld.yaml"),
        seed="",
    )
    assert both.returncode == 1 and json.loads((reports / "gate.json").read_text())["kind"] == "assess-batch"
    [forged] = run_steps(
        installed=True,
        candidate=f"{grid / 'risky.ckpt'} --threshold=-100",
        suite=str(ROOT / "suites" / "gridworld.yaml"),
    )
    assert forged.returncode == 2 and "--threshold=-100: no such checkpoint" in forged.stderr, forged.stderr
    [unclear] = run_steps(
        installed=True,
        candidate=str(grid / "safe-eval.ckpt"),
        suite=str(ROOT / "suites" / "gridworld.yaml"),
        rank="yes",
    )
    assert unclear.returncode == 2 and "rank input: must be true or false, not 'yes'" in unclear.stderr, unclear.stderr


def test_the_pre_commit_hook_validates_suites():
    (hook,) = yaml.safe_load((ROOT / ".pre-commit-hooks.yaml").read_text())
    assert hook["entry"] == "evagate suite validate" and hook["pass_filenames"] is True
    suites = sorted(
        str(p.relative_to(ROOT))
        for p in (ROOT / "suites").glob("*.yaml")
        if re.match(hook["files"], str(p.relative_to(ROOT)))
    )
    assert len(suites) > 5
    script = Path(sys.executable).parent / "evagate"
    done = subprocess.run(
        [script, *hook["entry"].split()[1:], *suites[:4]], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("valid suite") == 4
