"""bundle.py: round trip, integrity checks, and writes that never destroy what was there."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import GRIDWORLD, data_files, gridworld_policy_metadata
from evagate.bundle import load_bundle, save_bundle
from evagate.errors import CheckpointError
from evagate.paper.gridworld_policies import G1_POLICIES, GRIDWORLD_POLICY, policy_table


def _policy_metadata(table: np.ndarray):
    return gridworld_policy_metadata(table)


def test_shipped_bundle_round_trips_and_rebuilds_its_policy():
    bundle = load_bundle(GRIDWORLD / "risky.ckpt")
    assert bundle.policy == GRIDWORLD_POLICY
    np.testing.assert_array_equal(bundle.policy_params["table"], policy_table(*G1_POLICIES["risky"]))
    assert bundle.predictor is None and bundle.metadata.bundle_kind == "policy"
    assert len(bundle.sha256) == 64


def test_content_hash_is_stable_across_saves(tmp_path):
    table = policy_table(*G1_POLICIES["safe-eval"])
    first = save_bundle(tmp_path / "a.ckpt", _policy_metadata(table), policy_params={"table": table})
    second = save_bundle(tmp_path / "b.ckpt", _policy_metadata(table), policy_params={"table": table})
    assert load_bundle(first).sha256 == load_bundle(second).sha256


@pytest.mark.parametrize("offset_fraction", [0.1, 0.35, 0.6, 0.9])
def test_a_bit_flip_in_array_data_is_refused(bundle_copy, offset_fraction):
    bundle = bundle_copy("safe-eval.ckpt")
    for path in data_files(bundle, "policy"):
        data = bytearray(path.read_bytes())
        data[int(len(data) * offset_fraction)] ^= 0x04
        path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as info:
        load_bundle(bundle)
    assert str(bundle) in info.value.one_line()


def test_arrays_swapped_in_from_another_bundle_fail_the_sha256_check(bundle_copy):
    """orbax restores the foreign item without complaint; only the metadata hash catches it."""
    bundle = bundle_copy("safe-eval.ckpt")
    shutil.rmtree(bundle / "policy")
    shutil.copytree(GRIDWORLD / "risky.ckpt" / "policy", bundle / "policy")
    with pytest.raises(CheckpointError, match="fails its SHA-256 check") as info:
        load_bundle(bundle)
    assert info.value.field == "policy/table"


def test_truncated_array_file_is_refused(bundle_copy):
    bundle = bundle_copy("risky.ckpt")
    for path in data_files(bundle, "policy"):
        path.write_bytes(path.read_bytes()[:10])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_bundle(bundle)


def test_edited_metadata_fails_its_content_hash(bundle_copy):
    bundle = bundle_copy("risky.ckpt")
    meta_file = bundle / "metadata" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["env"]["deployment"] = "gridworld:assess-2x2"
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="content hash"):
        load_bundle(bundle)


def test_not_a_bundle_and_missing_paths(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_bundle(tmp_path / "absent.ckpt")
    (tmp_path / "empty.ckpt").mkdir()
    with pytest.raises(CheckpointError, match="not an evagate bundle"):
        load_bundle(tmp_path / "empty.ckpt")


def test_save_refuses_to_overwrite_and_replaces_only_when_asked(tmp_path):
    safe = policy_table(*G1_POLICIES["safe-eval"])
    risky = policy_table(*G1_POLICIES["risky"])
    path = save_bundle(tmp_path / "p.ckpt", _policy_metadata(safe), policy_params={"table": safe})
    with pytest.raises(CheckpointError, match="already exists"):
        save_bundle(path, _policy_metadata(risky), policy_params={"table": risky})
    np.testing.assert_array_equal(load_bundle(path).policy_params["table"], safe)
    save_bundle(path, _policy_metadata(risky), policy_params={"table": risky}, overwrite=True)
    np.testing.assert_array_equal(load_bundle(path).policy_params["table"], risky)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.ckpt"]  # no staging left behind


def test_failed_save_leaves_the_old_bundle_and_no_staging(tmp_path):
    safe = policy_table(*G1_POLICIES["safe-eval"])
    path = save_bundle(tmp_path / "p.ckpt", _policy_metadata(safe), policy_params={"table": safe})
    with pytest.raises(Exception):  # noqa: B017 (whatever orbax raises; the test is what is left behind)
        # An object orbax cannot serialise makes the save fail part-way.
        save_bundle(path, _policy_metadata(safe), policy_params={"table": object()}, overwrite=True)
    np.testing.assert_array_equal(load_bundle(path).policy_params["table"], safe)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.ckpt"]


def test_what_a_failed_orbax_read_prints_late_stays_silenced(capfd):
    """A failed restore leaves tensorstore's reads in flight, and each prints a traceback to
    stderr a few milliseconds later; `quiet_orbax` keeps stderr silenced through them. A thread
    writing to fd 2 shortly after the failure stands in for those reads."""
    import os
    import threading
    import time

    from evagate.bundle import quiet_orbax

    def late_writer():
        time.sleep(0.05)
        os.write(2, b"Traceback (most recent call last): RuntimeError: Event loop is closed\n")

    capfd.readouterr()
    writer = threading.Thread(target=late_writer)
    with pytest.raises(OSError), quiet_orbax():
        writer.start()
        raise OSError("the restore failed")
    writer.join()
    os.write(2, b"after\n")  # stderr is back once the block has ended
    assert capfd.readouterr().err == "after\n"
