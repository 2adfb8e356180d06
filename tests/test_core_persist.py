"""Saving and loading maps from Python: round trips, atomic writes, rejected files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from o2vmap import _core


def _map() -> _core.VoxelMap:
    m = _core.VoxelMap(voxel_size=0.1, feature_dim=16)
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    m.allocate_points(pts)
    m.split(int(m.leaf_ids()[3]))
    return m


def test_save_load_round_trip(tmp_path: Path) -> None:
    m = _map()
    path = tmp_path / "map.o2v"
    m.save(path)
    back = _core.VoxelMap.load(str(path))
    assert back.to_bytes() == m.to_bytes() == path.read_bytes()
    assert back.config == m.config
    pts = np.random.default_rng(1).normal(size=(100, 3)).astype(np.float32)
    np.testing.assert_array_equal(back.leaf_of_points(pts), m.leaf_of_points(pts))
    for a, b in zip(back.corner_lookup(pts), m.corner_lookup(pts), strict=True):
        np.testing.assert_array_equal(a, b)


def test_corrupt_truncated_and_foreign_files_are_rejected(tmp_path: Path) -> None:
    data = _map().to_bytes()
    cases = {
        "truncated": data[:-10],
        "checksum": data[:40] + bytes([data[40] ^ 0x55]) + data[41:],
        "version": data[:8] + (7).to_bytes(4, "little") + data[12:],
        "magic": b"PK\x03\x04" + data[4:],
    }
    for needle, blob in cases.items():
        path = tmp_path / f"{needle}.o2v"
        path.write_bytes(blob)
        with pytest.raises(_core.O2vFormatError, match=needle):
            _core.VoxelMap.load(path)
    assert issubclass(_core.O2vFormatError, ValueError)
    with pytest.raises(FileNotFoundError):
        _core.VoxelMap.load(tmp_path / "missing.o2v")


def test_failed_save_keeps_the_previous_file(tmp_path: Path) -> None:
    m = _map()
    path = tmp_path / "map.o2v"
    m.save(path)
    before = path.read_bytes()
    with pytest.raises(OSError):
        m.save(tmp_path / "no_such_dir" / "map.o2v")
    (tmp_path / "dir_target").mkdir()
    with pytest.raises(OSError):
        m.save(tmp_path / "dir_target")
    assert path.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
