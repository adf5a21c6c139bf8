"""liftcore.files: the one atomic-write helper."""

import json
import os
import stat

import numpy as np
import pytest

from liftcore.files import atomic_write, atomic_write_bytes, atomic_write_json, atomic_write_text


def test_writes_replace_the_target_whole_and_keep_its_mode(tmp_path):
    f = tmp_path / "a.txt"
    atomic_write_text(f, "first")
    assert f.read_text() == "first" and stat.S_IMODE(f.stat().st_mode) == 0o644
    os.chmod(f, 0o600)
    atomic_write_bytes(f, b"second")
    assert f.read_bytes() == b"second" and stat.S_IMODE(f.stat().st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temp file left


def test_a_failed_write_leaves_the_target_and_no_temp_file(tmp_path):
    f = tmp_path / "trip.json"
    atomic_write_text(f, "old")

    def half(fh):
        fh.write(b"half-writ")
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        atomic_write(f, half)
    assert f.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trip.json"]


def test_json_writes_numpy_scalars_as_numbers(tmp_path):
    f = atomic_write_json(tmp_path / "r.json", {"x": np.float64(1.5), "n": np.int64(3), "v": [np.float32(2.0)]})
    assert json.loads(f.read_text()) == {"x": 1.5, "n": 3.0, "v": [2.0]}
