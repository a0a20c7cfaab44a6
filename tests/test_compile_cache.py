"""The CLI's persistent compilation cache and exported kernels: a repeated command loads what the
first compiled and traced, the report does not change, a damaged export is traced again,
`--no-cache` writes nothing, and a folder others may write to is refused."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import GRIDWORLD, GRIDWORLD_SUITE, PREDICTOR, ROOT
from evagate.runtime.compile_cache import choose_cache, default_cache_dir


def _assess(cache_dir, out, *flags):
    env = {**os.environ, "EVAGATE_CACHE_DIR": str(cache_dir)}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "evagate",
            *flags,
            "assess",
            str(GRIDWORLD / "safe-eval.ckpt"),
            "--suite",
            str(GRIDWORLD_SUITE),
            "--predictor",
            str(PREDICTOR),
            "--json",
            str(out),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    report.pop("timings")
    report["provenance"].pop("created")
    return report


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """A first run into an empty cache -> (the cache it filled, a copy of it, its report)."""
    folder = tmp_path_factory.mktemp("first-run")
    report = _assess(folder / "cache", folder / "a.json")
    return folder / "cache", shutil.copytree(folder / "cache", folder / "as-written", symlinks=True), report


def _as_first_written(first_run):
    """The first run's cache, in the folder it was written to, as that run left it. (A copy in
    another folder is not the same cache: a run there compiled all 26 of its kernels again.)"""
    cache, written, report = first_run
    shutil.rmtree(cache)
    return shutil.copytree(written, cache, symlinks=True), report


@pytest.mark.slow
def test_second_run_hits_the_cache_and_gives_the_same_report(first_run, tmp_path):
    cache, first = _as_first_written(first_run)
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


def _key(path):
    return path.name.split("-")[0]


def _named_by_content(path):
    import hashlib

    return path.name == f"{_key(path)}-{hashlib.sha256(path.read_bytes()).hexdigest()[:32]}.jaxexport"


@pytest.mark.slow
def test_a_replaced_or_foreign_export_is_traced_again_and_cannot_change_the_verdict(first_run, tmp_path):
    """Another kernel's bytes under a kernel's name fail the name's hash; under a name whose hash
    they match, they deserialize but do not run with this kernel's arguments. Both are traced
    again, stored anew, and the report is unchanged."""
    cache, first = _as_first_written(first_run)
    exports = sorted((cache / "exported").iterdir())
    assert len(exports) >= 2 and all(_named_by_content(path) for path in exports)
    target, other = exports[0], exports[1]
    target.write_bytes(other.read_bytes())  # replaced in place: the name's hash no longer matches
    assert _assess(cache, tmp_path / "b.json") == first
    import hashlib

    forged = target.with_name(f"{_key(target)}-{hashlib.sha256(other.read_bytes()).hexdigest()[:32]}.jaxexport")
    for path in (cache / "exported").glob(f"{_key(target)}-*"):
        path.unlink()
    forged.write_bytes(other.read_bytes())  # a matching name, but the wrong kernel
    assert _assess(cache, tmp_path / "c.json") == first
    restored = sorted((cache / "exported").glob(f"{_key(target)}-*"))
    assert len(restored) == 1 and _named_by_content(restored[0]) and restored[0].read_bytes() != other.read_bytes()


def test_a_cache_with_anything_others_may_write_or_own_is_refused(tmp_path):
    cache = tmp_path / "cache"
    assert choose_cache(cache).directory == cache
    (cache / "exported").mkdir(mode=0o700)
    (cache / "exported").chmod(0o777)
    refused = choose_cache(cache)
    assert refused.directory is None and "exported is writable by other users" in refused.note
    (cache / "exported").chmod(0o700)
    os.symlink("/tmp", cache / "exported" / "elsewhere")
    assert "symbolic link" in choose_cache(cache).note
    (cache / "exported" / "elsewhere").unlink()
    if os.getuid() == 0:  # only root can give a file to another user
        (cache / "foreign").write_text("")
        os.chown(cache / "foreign", 12345, 12345)
        assert "belongs to another user" in choose_cache(cache).note


@pytest.mark.slow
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


def test_the_export_key_changes_with_any_traced_package(monkeypatch):
    import importlib.metadata

    from evagate.runtime import exported

    real_version = importlib.metadata.version
    exported.code_identity.cache_clear()
    before = exported.code_identity()
    for package in ("flax", "brax", "mujoco", "optax"):
        monkeypatch.setattr(
            importlib.metadata,
            "version",
            lambda name, package=package: "0.0.0+other" if name == package else real_version(name),
        )
        exported.code_identity.cache_clear()
        assert exported.code_identity() != before, package
    monkeypatch.undo()
    exported.code_identity.cache_clear()


def test_the_export_key_changes_with_any_edit_to_evagate(tmp_path):
    """The key covers the source of the whole package (the environments and policies traced into a
    kernel live outside evagate.runtime): an edited rollout is never served a kernel of the old one."""
    import evagate
    from evagate.runtime import exported

    package = Path(evagate.__file__).resolve().parent
    assert exported.PACKAGE_ROOT == package
    copy = shutil.copytree(package, tmp_path / "evagate", ignore=shutil.ignore_patterns("__pycache__"))
    assert exported.source_identity(copy) == exported.source_identity(package)
    rollout = copy / "envs" / "rollout.py"
    source = rollout.read_text()
    assert "discounted_sum(r, a, gamma)" in source
    rollout.write_text(source.replace("discounted_sum(r, a, gamma)", "discounted_sum(r, a, 1.0)"))
    assert exported.source_identity(copy) != exported.source_identity(package)


def test_an_export_is_loaded_and_compiled_once_per_process(tmp_path, monkeypatch):
    """Many gates in one process (a batch, a benchmark) read a stored export once and reuse its
    compiled kernel; the results are the traced function's."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from evagate.runtime import exported

    monkeypatch.setenv(exported.EXPORT_ENV, str(tmp_path / "exported"))
    loads = []
    deserialize = jax.export.deserialize
    monkeypatch.setattr(jax.export, "deserialize", lambda data: loads.append(1) or deserialize(data))

    def kernel(x, y):
        return jnp.sin(x) * y

    args = (np.arange(4, dtype=np.float32), np.float32(2.0))
    results = [exported.exported_call(kernel, args, {"name": "test-kernel"})() for _ in range(3)]
    assert len(list((tmp_path / "exported").iterdir())) == 1
    assert len(loads) == 1  # stored by the first call, read back once, then reused
    for result in results:
        np.testing.assert_allclose(result, np.sin(args[0]) * 2.0, rtol=1e-6)


def test_a_cache_below_a_folder_others_may_write_is_refused(tmp_path, monkeypatch):
    """Whoever can write a folder above the cache can rename the cache and put their own in its
    place; a sticky folder (as /tmp is) lets only an entry's owner rename it."""
    above = tmp_path / "shared"
    above.mkdir()
    above.chmod(0o777)
    refused = choose_cache(above / "mine" / "cache")
    assert refused.directory is None and f"{above}, a folder above" in refused.note
    above.chmod(0o1777)
    assert choose_cache(above / "mine" / "cache").directory == above / "mine" / "cache"
    above.chmod(0o775)  # its group may write it: a user's own folders are so under umask 002
    assert choose_cache(above / "mine" / "cache").directory == above / "mine" / "cache"


def test_the_folders_a_cache_needs_are_made_private_whatever_the_umask(tmp_path):
    old = os.umask(0o002)
    try:
        made = choose_cache(tmp_path / "xdg" / "evagate" / "jax")
    finally:
        os.umask(old)
    assert made.directory == tmp_path / "xdg" / "evagate" / "jax", made.note
    for level in (tmp_path / "xdg", tmp_path / "xdg" / "evagate", made.directory):
        assert level.stat().st_mode & 0o777 == 0o700


def test_an_empty_cache_dir_means_the_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("EVAGATE_CACHE_DIR", str(tmp_path / "default"))
    result = subprocess.run(
        [sys.executable, "-m", "evagate", "-v", "--cache-dir", "", "suite", "schema"],
        capture_output=True,
        text=True,
        env={**os.environ},
    )
    assert result.returncode == 0 and f"compilation cache {tmp_path / 'default'}" in result.stderr, result.stderr
