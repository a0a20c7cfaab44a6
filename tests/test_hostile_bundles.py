"""Candidate bundles built to break the loader (a hostile pull request): metadata whose content
hash is correct but whose contents are not what a network is. Each is refused as bad input, a
one-line exit 2 naming the file and field, before any array is read where the claim alone is
enough; never a traceback, an exit 3 or memory beyond the bundle limit."""

from __future__ import annotations

import json
import shutil

import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE

BREAKOUT_A2C = GRIDWORLD.parent / "minatar" / "breakout-a2c.ckpt"
BREAKOUT_SUITE = GRIDWORLD_SUITE.parent / "breakout.yaml"


def edited(tmp_path, source, change, name="candidate.ckpt", rehash=True):
    """A copy of `source` whose metadata JSON `change` edits (in place, or by returning the raw
    text), its content hash recomputed so that only the edit is wrong."""
    target = tmp_path / name
    shutil.copytree(source, target)
    item = target / "metadata" / "metadata"
    data = json.loads(item.read_text())
    text = change(data)
    if text is None:
        if rehash:
            data["content_sha256"] = _hash(data)
        text = json.dumps(data)
    item.write_text(text)
    return target


def _hash(data):
    import hashlib

    body = {key: value for key, value in data.items() if key != "content_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def nested(depth):
    value: object = 1
    for _ in range(depth):
        value = [value]
    return value


def set_config(key, value):
    def change(data):
        data["policy"]["config"][key] = value

    return change


def refused(result, field, words=""):
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert "Traceback" not in result.output and "rerun with --debug" not in result.stderr, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert "candidate.ckpt" in line and field in line and words in line, line
    assert len(line) < 400, len(line)  # the candidate cannot fill the log
    return line


@pytest.mark.parametrize(
    "change, field, words",
    [
        (set_config("cols", [[4], [4]]), "metadata.policy", "configuration"),  # unhashable: compiled-function caches
        (set_config("kind", "categorical-mlp"), "metadata.policy.config", "may not set 'kind'"),
        (lambda d: d["policy"].update(kind="k" * 100_000), "metadata.policy.kind", "pattern"),
        (lambda d: d.setdefault("training", {}).update(x=nested(900)), "metadata", "deeper than 64"),
        (lambda d: '{"a":' * 100_000 + "1" + "}" * 100_000, "metadata", "deeper than 64"),
        (lambda d: d["arrays"]["policy/table"].update(shape=[10**18]), "metadata.arrays", "at most 256 MiB"),
        (lambda d: d["arrays"]["policy/table"].update(dtype="<c8"), "metadata.arrays.policy/table.dtype", "complex"),
        (lambda d: d["arrays"]["policy/table"].update(shape=[2, 4, 5]), "policy/table", "where its metadata lists"),
    ],
)
def test_a_hostile_gridworld_candidate_is_bad_input(cli, tmp_path, change, field, words):
    candidate = edited(tmp_path, GRIDWORLD / "risky.ckpt", change)
    refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), field, words)


def test_a_plugin_kind_the_candidate_names_is_not_advertised_for_installation(cli, tmp_path):
    """The bundle picks the plugin's name: the error names it, but never asks to install it."""
    candidate = edited(tmp_path, GRIDWORLD / "risky.ckpt", lambda d: d["policy"].update(kind="evil-kinds/net"))
    line = refused(cli("assess", candidate, "--suite", GRIDWORLD_SUITE), "metadata.policy.kind", "evil-kinds/net")
    assert "pip" not in line, line


@pytest.mark.parametrize("layers", [5, 10**9])
def test_a_network_config_its_arrays_do_not_fit_is_bad_input(cli, tmp_path, layers):
    """Breakout's categorical MLP told it has more layers than its arrays hold: flax raises while
    the policy is traced (ScopeParamShapeError), which is a layout the kind does not take."""
    candidate = edited(tmp_path, BREAKOUT_A2C, set_config("layers", layers))
    refused(cli("assess", candidate, "--suite", BREAKOUT_SUITE), "policy", "do not fit policy kind")


def _suite_with(tmp_path, edit):
    import yaml

    data = yaml.safe_load(GRIDWORLD_SUITE.read_text())
    edit(data)
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _assessment_states(data, value):
    data["assessment"]["start_states"] = value


@pytest.mark.parametrize(
    "edit, field, words",
    [
        (lambda d: d["gate"].update(threshold=float("nan")), "gate.threshold", "finite"),
        (lambda d: d["gate"].update(threshold=float("-inf")), "gate.threshold", "finite"),
        (lambda d: d["gate"].update(baseline_margin=float("inf")), "gate.baseline_margin", "finite"),
        (lambda d: _assessment_states(d, "empty.npz"), "assessment.start_states", "k = 0"),
    ],
)
def test_a_suite_that_would_pass_anything_is_bad_input(cli, tmp_path, edit, field, words):
    """Suites are trusted, but a typo must not become a gate that passes every candidate: a NaN or
    infinite threshold or margin, or a start-state file of no states."""
    import numpy as np

    np.savez(tmp_path / "empty.npz", grid=np.zeros((0, 4, 4)))
    result = cli("suite", "validate", _suite_with(tmp_path, edit))
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert field in result.stderr and words in result.stderr, result.stderr


def test_an_infinite_threshold_on_the_command_line_is_bad_input(cli):
    result = cli("assess", GRIDWORLD / "risky.ckpt", "--suite", GRIDWORLD_SUITE, "--threshold", "-inf")
    assert result.exit_code == 2 and "finite" in result.stderr, result.output
