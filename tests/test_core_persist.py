"""Saving and loading maps from Python: round trips, atomic writes, rejected files."""

from __future__ import annotations

import struct
import zlib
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


FIXTURES = Path(__file__).resolve().parents[1] / "crates" / "o2v_core" / "tests" / "data" / "maps"


FORMAT_VERSION = 2  # crates/o2v_core/src/persist.rs, the version the fixtures under FIXTURES are written in


def _frame(payload: bytes) -> bytes:
    """A map file around ``payload`` with a correct length and CRC-32 (the format's frame)."""
    header = b"O2VMAP\x00\x01" + FORMAT_VERSION.to_bytes(4, "little") + len(payload).to_bytes(8, "little")
    return header + payload + zlib.crc32(payload).to_bytes(4, "little")


def _instance_weights_offset(payload: bytes, n: int, dim: int) -> int:
    """Byte offset of the first instance weight in ``payload`` (INST is the last section, its size is fixed by n, D)."""
    start = len(payload) - (84 + 4 * n * dim + 60 * n)
    assert payload[start : start + 4] == b"INST"
    return start + 4 + 8 + 8 + 4 * n * dim + 8


def test_saved_maps_of_the_current_format_load_and_reencode_identically() -> None:
    paths = sorted(FIXTURES.glob("*.o2vmap"))
    assert len(paths) >= 5
    for path in paths:
        assert int.from_bytes(path.read_bytes()[8:12], "little") == FORMAT_VERSION, path.name
        m = _core.VoxelMap.load(path)
        assert m.to_bytes() == path.read_bytes(), path.name


@pytest.mark.parametrize(("value", "shown"), [(float("nan"), "NaN"), (float("inf"), "inf"), (-1.0, "-1")])
def test_a_bad_instance_weight_with_a_valid_checksum_is_refused(tmp_path: Path, value: float, shown: str) -> None:
    # issue 17: such files loaded and queries then returned NaN scores
    data = (FIXTURES / "instances_only_f32.o2vmap").read_bytes()
    m = _core.VoxelMap.from_bytes(data)
    n, dim = m.num_instances, int(m.config["feature_dim"])
    assert n > 0
    payload = bytearray(data[20:-4])
    at = _instance_weights_offset(bytes(payload), n, dim)
    assert struct.unpack_from("<f", payload, at)[0] == pytest.approx(float(m.instances()["weights"][0]))
    struct.pack_into("<f", payload, at, value)
    path = tmp_path / "bad.o2vmap"
    path.write_bytes(_frame(bytes(payload)))
    with pytest.raises(_core.O2vFormatError, match=rf"section INST, weights: weights\[0\] = {shown}"):
        _core.VoxelMap.load(path)
    # the unchanged payload, re-framed the same way, loads: only the weight was wrong
    assert _core.VoxelMap.from_bytes(_frame(data[20:-4])).to_bytes() == data


def test_a_map_that_could_not_be_loaded_back_cannot_be_made() -> None:
    with pytest.raises(ValueError, match="depth_max"):
        _core.VoxelMap(depth_max=float("inf"))
