"""Atomic writes: the old file survives a failed write, no temporary file is left behind, and a
new file gets the permissions of any other new file (not mkstemp's owner-only 0600)."""

from __future__ import annotations

import os

import pytest

from evagate.errors import RuntimeFailure
from evagate.runtime.atomic import write_text_atomic


def test_new_file_has_the_umask_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "report.json", "{}")
    finally:
        os.umask(umask)
    assert (tmp_path / "report.json").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "report.json"
    target.write_text("old")

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(RuntimeFailure, match="could not be written: disk full") as failed:
        write_text_atomic(target, "new")
    assert failed.value.file == str(target)  # the one line names the file (exit 3)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]
