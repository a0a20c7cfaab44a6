"""envs/static.py: `suite validate` checks gymnax and gridworld suites from recorded specs, without
starting JAX, and the recorded specs are those of the live adapters."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import ASSETS, ROOT
from evagate.envs.record_specs import live_specs
from evagate.envs.static import SPECS_PATH


@pytest.mark.slow
def test_the_recorded_specs_are_the_live_adapters():
    assert json.loads(SPECS_PATH.read_text()) == live_specs(), "rerun: python -m evagate.envs.record_specs"


def _validate_without_jax(suite) -> tuple[int, bool, str]:
    """`evagate suite validate SUITE` in a fresh process: (exit code, JAX imported?, stderr)."""
    probe = (
        "import sys\nfrom evagate.cli import app\n"
        "try:\n    app(['suite', 'validate', sys.argv[1]])\nexcept SystemExit as e:\n    code = e.code\n"
        "print(code, 'jax' in sys.modules, file=sys.stderr)"
    )
    done = subprocess.run([sys.executable, "-c", probe, str(suite)], capture_output=True, text=True, cwd=ROOT)
    code, imported = done.stderr.strip().splitlines()[-1].split()
    return int(code), imported == "True", done.stderr


@pytest.mark.slow
def test_suite_validate_answers_without_jax_and_still_checks_the_start_states():
    assert _validate_without_jax(ROOT / "suites" / "breakout.yaml")[:2] == (0, False)
    assert _validate_without_jax(ROOT / "suites" / "gridworld.yaml")[:2] == (0, False)
    assert _validate_without_jax(ROOT / "suites" / "cartpole-real.yaml")[:2] == (0, False)  # gymnax + gymnasium
    code, imported, stderr = _validate_without_jax(ASSETS / "bad_state.yaml")  # a cell outside the grid
    assert (code, imported) == (2, False) and "assessment.start_states: state 1 (5, 0) is outside" in stderr
