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
