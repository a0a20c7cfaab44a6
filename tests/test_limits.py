"""Files and sizes a hostile or mistaken input can claim: every one is a one-line exit 2 before
anything large is read or run (evagate.runtime.safe_files, the suite's limits)."""

from __future__ import annotations

import os
import shutil
import zipfile

import numpy as np
import pytest
import yaml

from conftest import GRIDWORLD, GRIDWORLD_SUITE, ROOT
from evagate.runtime.safe_files import NPZ_MAX_BYTES

RISKY = GRIDWORLD / "risky.ckpt"


def _assert_exit_2(result, *words):
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1, result.stderr
    for word in words:
        assert word in result.stderr, (word, result.stderr)


@pytest.mark.parametrize(
    "make, word",
    [
        (lambda p: os.symlink("/dev/zero", p), "symbolic link"),
        (lambda p: os.mkfifo(p), "pipe, socket or device"),
    ],
)
def test_a_bundle_holding_a_link_or_a_pipe_is_refused_unread(cli, tmp_path, make, word):
    bundle = tmp_path / "candidate.ckpt"
    shutil.copytree(RISKY, bundle)
    make(bundle / "policy" / "extra")
    _assert_exit_2(cli("assess", bundle, "--suite", GRIDWORLD_SUITE), "candidate.ckpt", word)


def test_a_bundle_that_is_a_link_is_refused(cli, tmp_path):
    os.symlink(RISKY, tmp_path / "link.ckpt")
    _assert_exit_2(cli("assess", tmp_path / "link.ckpt", "--suite", GRIDWORLD_SUITE), "symbolic link")


def _gridworld_with_states(tmp_path, states_name):
    data = yaml.safe_load(GRIDWORLD_SUITE.read_text())
    data["assessment"]["start_states"] = states_name
    data["gate"].pop("predictor")
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump(data))
    return suite


def _npy_header(shape, dtype="<f4") -> bytes:
    import io

    from numpy.lib import format as npy_format

    buffer = io.BytesIO()
    npy_format.write_array_header_1_0(buffer, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buffer.getvalue()  # magic string and header


@pytest.mark.slow
def test_a_start_state_zip_bomb_is_refused_from_its_header(cli, tmp_path):
    """A few MB that inflate past the limit: refused from the .npy header, before numpy allocates."""
    count = NPZ_MAX_BYTES // 4 + 1024
    with zipfile.ZipFile(tmp_path / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("cell.npy", "w", force_zip64=True) as entry:
            entry.write(_npy_header((count,)))
            zeros = bytes(64 * 1024 * 1024)
            for _ in range(count * 4 // len(zeros) + 1):
                entry.write(zeros)
    assert (tmp_path / "bomb.npz").stat().st_size < 8 * 1024 * 1024
    suite = _gridworld_with_states(tmp_path, "bomb.npz")
    _assert_exit_2(cli("suite", "validate", suite), "assessment.start_states", "limit")


def test_a_header_that_claims_more_than_its_entry_holds_is_refused(cli, tmp_path):
    with zipfile.ZipFile(tmp_path / "liar.npz", "w") as archive:
        archive.writestr("cell.npy", _npy_header((1_000_000, 2)) + bytes(16))
    _assert_exit_2(cli("suite", "validate", _gridworld_with_states(tmp_path, "liar.npz")), "declares")


def test_start_states_of_strings_are_refused(cli, tmp_path):
    np.savez(tmp_path / "strings.npz", cell=np.array([["0", "0"], ["1", "0"], ["1", "1"]]))
    _assert_exit_2(
        cli("suite", "validate", _gridworld_with_states(tmp_path, "strings.npz")), "start states are numbers"
    )


def test_a_start_state_file_that_is_a_link_is_refused(cli, tmp_path):
    os.symlink(ROOT / "suites" / "breakout.states.npz", tmp_path / "linked.npz")
    _assert_exit_2(cli("suite", "validate", _gridworld_with_states(tmp_path, "linked.npz")), "symbolic link")


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("assessment", "rollouts_per_state", 10**9),
        ("deployment", "query_states", 10**9),
        ("deployment", "horizon", 2 * 10**8),
        ("deployment", "horizon", 10**12),
        ("assessment", "horizon", 10**7),
    ],
)
def test_sizes_over_the_limits_are_refused_before_any_rollout(cli, tmp_path, section, key, value):
    data = yaml.safe_load(GRIDWORLD_SUITE.read_text())
    data[section][key] = value
    data["gate"].pop("predictor")
    suite = tmp_path / "big.yaml"
    suite.write_text(yaml.safe_dump(data))
    _assert_exit_2(cli("suite", "validate", suite), f"{section}.{key}")
    _assert_exit_2(
        cli("assess", RISKY, "--suite", suite, "--predictor", GRIDWORLD / "predictor.ckpt"), f"{section}.{key}"
    )


def test_k_times_m_times_horizon_over_the_limit_is_refused(cli, tmp_path):
    data = yaml.safe_load(GRIDWORLD_SUITE.read_text())
    data["assessment"].update(rollouts_per_state=1024, horizon=5000)  # 3 x 1024 x 5000 steps
    suite = tmp_path / "costly.yaml"
    suite.write_text(yaml.safe_dump(data))
    _assert_exit_2(cli("suite", "validate", suite), "k x M x H_A", "assessment.horizon")


def test_deeply_nested_yaml_and_aliases_are_refused(cli, tmp_path):
    deep = tmp_path / "deep.yaml"
    deep.write_text("name: " + "[" * 100_000 + "]" * 100_000 + "\n")
    # Refused before the parser, which would take minutes over 100,000 levels.
    _assert_exit_2(cli("suite", "validate", deep), "deep.yaml", "nested more than 64 levels deep")
    # Brackets inside quotes count too, so a quote cannot hide them; 64 levels are still read.
    deep.write_text("name: '" + "[" * 65 + "'\n")
    _assert_exit_2(cli("suite", "validate", deep), "nested more than 64 levels deep")
    deep.write_text("name: " + "[" * 64 + "]" * 64 + "\n")
    schema_only = cli("suite", "validate", deep)  # parsed; then refused by the schema (name: a list)
    assert schema_only.exit_code == 2 and "levels deep" not in schema_only.stderr, schema_only.stderr
    assert "name: Input should be a valid string" in schema_only.stderr
    bomb = tmp_path / "aliases.yaml"
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [
        f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}]"
        for i in range(1, 10)
    ]
    bomb.write_text("\n".join(lines) + "\n")
    _assert_exit_2(cli("suite", "validate", bomb), "aliases")


def test_a_suite_that_is_not_a_regular_file_is_refused(cli, tmp_path):
    os.mkfifo(tmp_path / "pipe.yaml")
    _assert_exit_2(cli("suite", "validate", tmp_path / "pipe.yaml"), "not a regular file")
