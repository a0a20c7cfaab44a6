"""The CLI's persistent compilation cache and exported kernels: a repeated command loads what the
first compiled and traced, the report does not change, a damaged export is traced again,
`--no-cache` writes nothing, and a folder others may write to is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, ROOT
from evagate.compile_cache import choose_cache, default_cache_dir


def _assess(cache_dir, out, *flags):
    env = {**os.environ, "EVAGATE_CACHE_DIR": str(cache_dir)}
    result = subprocess.run(
        [sys.executable, "-m", "evagate", *flags, "assess", str(GRIDWORLD / "safe-eval.ckpt"), "--suite",
         str(GRIDWORLD_SUITE), "--predictor", str(PREDICTOR), "--json", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    report.pop("timings")
    report["provenance"].pop("created")
    return report


def test_second_run_hits_the_cache_and_gives_the_same_report(tmp_path):
    cache = tmp_path / "cache"
    first = _assess(cache, tmp_path / "a.json")
    entries = sorted(os.listdir(cache))
    assert entries, "the first run wrote no compiled kernels"
    exports = sorted((cache / "exported").iterdir())
    assert exports, "the first run stored no exported kernel"
    second = _assess(cache, tmp_path / "b.json")
    assert sorted(os.listdir(cache)) == entries  # every kernel came from the cache
    assert sorted((cache / "exported").iterdir()) == exports
    assert first == second
    # A damaged export is dropped and traced again, never an error.
    exports[0].write_bytes(b"not an export")
    assert _assess(cache, tmp_path / "c.json") == first


def test_no_cache_writes_nothing(tmp_path):
    cache = tmp_path / "cache"
    _assess(cache, tmp_path / "a.json", "--no-cache")
    assert not cache.exists()


def test_cache_folder_is_private_and_a_shared_one_is_refused(tmp_path, monkeypatch):
    mine = choose_cache(tmp_path / "new")
    assert mine.directory == tmp_path / "new" and (mine.directory.stat().st_mode & 0o777) == 0o700
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    refused = choose_cache(shared)
    assert refused.directory is None and "writable by other users" in refused.note
    monkeypatch.delenv("EVAGATE_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "evagate" / "jax"
