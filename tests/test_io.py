"""Atomic result files."""

import json
import os

import numpy as np
import pytest

from asmc_jax import io


def test_npz_and_json_round_trip(tmp_path):
    io.write_npz_atomic(tmp_path / "a.npz", x=np.arange(3.0))
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], [0.0, 1.0, 2.0])
    io.write_json_atomic(tmp_path / "m.json", {"a": np.float32(1.5), "b": float("nan"), "c": np.array([1, 2])})
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 1.5, "b": None, "c": [1, 2]}
    assert sorted(os.listdir(tmp_path)) == ["a.npz", "m.json"]
    assert (os.stat(tmp_path / "a.npz").st_mode & 0o044) == 0o044  # readable by others, like any result file


def test_failure_leaves_previous_file_and_no_temporary(tmp_path):
    target = tmp_path / "r.json"
    io.write_json_atomic(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as tmp:
            tmp.write_text('{"v": 2, "trunc')
            raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"v": 1}
    assert os.listdir(tmp_path) == ["r.json"]


def test_data_and_rename_reach_the_disk_and_failures_are_one_line(tmp_path, monkeypatch):
    """The temporary file is fsynced before the rename and the folder after it; a write that fails (a file
    where the folder should be, a full disk) is a WriteError naming the file, and leaves no temporary."""
    import errno

    synced = []
    real = os.fsync
    monkeypatch.setattr(io.os, "fsync", lambda fd: synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
                        or real(fd))
    io.write_json_atomic(tmp_path / "r.json", {"v": 1})
    assert len(synced) == 2 and synced[0].startswith(".r.json.") and synced[1] == tmp_path.name
    (tmp_path / "afile").write_text("")
    with pytest.raises(io.WriteError, match="cannot write '.*afile/x.json': '.*afile' is a file, not a folder"):
        io.write_json_atomic(tmp_path / "afile" / "x.json", {})

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(io.os, "replace", full)
    with pytest.raises(io.WriteError, match="r.json': No space left on device"):
        io.write_json_atomic(tmp_path / "r.json", {"v": 2})
    assert json.loads((tmp_path / "r.json").read_text()) == {"v": 1}
    assert sorted(os.listdir(tmp_path)) == ["afile", "r.json"]


def test_stale_temporaries_are_removed(tmp_path):
    (tmp_path / "keep.json").write_text("{}")
    (tmp_path / ".keep.json.abc123.tmp").write_text("{")
    (tmp_path / ".chunk_000001.parquet.k9.parquet.tmp").write_bytes(b"PAR1")
    removed = io.remove_stale_temps(tmp_path)
    assert sorted(p.name for p in removed) == [".chunk_000001.parquet.k9.parquet.tmp", ".keep.json.abc123.tmp"]
    assert os.listdir(tmp_path) == ["keep.json"] and io.remove_stale_temps(tmp_path / "none") == []
