"""suite.py: schema, canonical hashes, and one-line errors that name the file and the field."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ASSETS, GRIDWORLD_SUITE, ROOT
from evagate.errors import EXIT_BAD_INPUT, SuiteError
from evagate.suite import load_suite, suite_json_schema


def test_gridworld_suite_loads_with_inline_states():
    loaded = load_suite(GRIDWORLD_SUITE)
    assert loaded.suite.deployment.env == "gridworld:deploy-4x4"
    assert loaded.suite.assessment_env == "gridworld:assess-2x2"
    assert loaded.suite.gate.rule == "point"
    np.testing.assert_array_equal(loaded.start_states["inline"], [[0, 0], [1, 0], [1, 1]])
    assert loaded.num_start_states == 3


def test_npz_states_are_read_relative_to_the_suite_and_hashed(tmp_path):
    loaded = load_suite(ASSETS / "gridworld_npz.yaml")
    np.testing.assert_array_equal(loaded.start_states["cell"], [[0, 0], [1, 0], [1, 1]])
    # Same suite text, other bytes in the named file: another identity.
    shutil.copy(ASSETS / "gridworld_npz.yaml", tmp_path / "s.yaml")
    np.savez(tmp_path / "gridworld.states.npz", cell=np.array([[0, 0], [1, 0], [1, 0]], dtype=np.int32))
    other = load_suite(tmp_path / "s.yaml")
    assert other.sha256 != loaded.sha256
    assert other.protocol_sha256 != loaded.protocol_sha256


def test_hash_ignores_formatting_but_not_content(tmp_path):
    base = load_suite(GRIDWORLD_SUITE)
    reformatted = tmp_path / "g.yaml"
    text = GRIDWORLD_SUITE.read_text()
    reformatted.write_text("# another comment\n" + text.replace("horizon: 20 ", "horizon:    20 "))
    assert load_suite(reformatted).sha256 == base.sha256

    retuned = tmp_path / "t.yaml"
    retuned.write_text(text.replace("threshold: 0.0", "threshold: 0.5"))
    changed = load_suite(retuned)
    assert changed.sha256 != base.sha256
    # The gate is not part of what a predictor depends on.
    assert changed.protocol_sha256 == base.protocol_sha256


@pytest.mark.parametrize(
    "asset, field, words",
    [
        ("malformed.yaml", "line 5", "malformed YAML"),
        ("unknown_key.yaml", "assessment.gama", "Extra inputs"),
        ("unknown_env.yaml", "deployment.env", "unknown environment 'gymnax:Pong-MinAtar'"),
        ("missing_npz.yaml", "assessment.start_states", "'missing.states.npz' not found"),
        ("corrupt_npz.yaml", "assessment.start_states", "not a readable .npz"),
        ("not_mapping.yaml", None, "must be a YAML mapping"),
    ],
)
def test_bad_suites_raise_one_line_naming_file_and_field(asset, field, words):
    with pytest.raises(SuiteError) as info:
        load_suite(ASSETS / asset)
    error = info.value
    assert error.exit_code == EXIT_BAD_INPUT
    line = error.one_line()
    assert "\n" not in line
    assert asset in line and words in line
    if field:
        assert field in line


@pytest.mark.parametrize(
    "old, new, field",
    [
        ("horizon: 20 ", "horizon: true ", "deployment.horizon"),
        ("threshold: 0.0", "threshold: false", "gate.threshold"),
        ("[1, 0]", "[true, 0]", "assessment.start_states"),
        ("threshold: 0.0", "threshold: '0.5'", "gate.threshold"),
    ],
)
def test_a_boolean_or_a_string_is_not_read_as_a_number(tmp_path, old, new, field):
    """YAML's true would otherwise be read as 1 (a horizon of 1 step, a threshold of 1), and a
    quoted '0.5' as 0.5."""
    text = GRIDWORLD_SUITE.read_text()
    assert text.count(old) == 1
    path = tmp_path / "bool.yaml"
    path.write_text(text.replace(old, new))
    with pytest.raises(SuiteError) as info:
        load_suite(path)
    line = info.value.one_line()
    assert "bool.yaml" in line and field in line and "expected a number, not the" in line, line


def test_a_key_given_twice_is_refused_not_overridden(tmp_path):
    """YAML keeps the last of two equal keys: a reviewer reading the first would approve another suite."""
    text = GRIDWORLD_SUITE.read_text()
    path = tmp_path / "twice.yaml"
    path.write_text(text.replace("horizon: 20 ", "horizon: 20\n  horizon: 5 ", 1))
    with pytest.raises(SuiteError) as info:
        load_suite(path)
    assert "twice.yaml" in info.value.one_line() and "key 'horizon' is given twice" in info.value.one_line()


def test_nan_in_a_start_state_file_is_refused(tmp_path):
    shutil.copy(ASSETS / "gridworld_npz.yaml", tmp_path / "s.yaml")
    np.savez(tmp_path / "gridworld.states.npz", cell=np.array([[0, 0], [1, 0], [1, 1]], dtype=np.int32))
    load_suite(tmp_path / "s.yaml")  # integers: finite
    np.savez(tmp_path / "gridworld.states.npz", cell=np.array([[0, 0], [1, np.nan], [1, 1]]))
    with pytest.raises(SuiteError) as info:
        load_suite(tmp_path / "s.yaml")
    line = info.value.one_line()
    assert "assessment.start_states" in line and "holds NaN or infinite values" in line, line


def test_a_number_yaml_reads_as_text_is_refused_with_the_spelling_it_reads(tmp_path):
    """YAML 1.1 reads -1e3 as a string: the error says how to write the number so that it is one."""
    path = tmp_path / "exp.yaml"
    path.write_text(GRIDWORLD_SUITE.read_text().replace("threshold: 0.0", "threshold: -1e3", 1))
    with pytest.raises(SuiteError) as info:
        load_suite(path)
    assert "gate.threshold" in info.value.one_line() and "write -1.0e+03" in info.value.one_line()
    path.write_text(GRIDWORLD_SUITE.read_text().replace("threshold: 0.0", "threshold: -1.0e+03", 1))
    assert load_suite(path).suite.gate.threshold == -1000.0


def test_missing_suite_file():
    with pytest.raises(SuiteError, match="no such suite file"):
        load_suite(ASSETS / "nope.yaml")


def test_schema_forbids_unknown_keys():
    schema = suite_json_schema()
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {"name", "deployment", "assessment", "gate"}
    assert schema["$defs"]["Gate"]["properties"]["rule"]["enum"] == ["lower-bound", "point"]


def test_suite_and_report_modules_import_no_jax():
    code = (
        "import sys; import evagate.suite, evagate.report.record, evagate.report.schema, evagate.report.history, "
        "evagate.report.terminal, evagate.errors; "
        "bad = [m for m in ('jax', 'flax', 'orbax') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
