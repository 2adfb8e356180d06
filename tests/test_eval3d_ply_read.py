"""o2vmap's PLY reader (used by eval-3d's ground-truth readers) against files written by plyfile, every encoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from o2vmap.io.ply_read import PlyError, read_ply

plyfile = pytest.importorskip("plyfile", reason="the reference writer is plyfile (pip install 'o2vmap[dev]')")


def _write(path: Path, faces_per_row: list[int], text: bool, byte_order: str) -> tuple[np.ndarray, list[list[int]]]:
    rng = np.random.default_rng(len(faces_per_row))
    n = 20
    verts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f8"), ("red", "u1"), ("label", "u2"), ("s", "i2")])
    verts["x"], verts["y"], verts["z"] = rng.normal(size=(3, n))
    verts["red"] = rng.integers(0, 255, n)
    verts["label"] = rng.integers(0, 1200, n)
    verts["s"] = rng.integers(-300, 300, n)
    lists = [rng.integers(0, n, size=k).tolist() for k in faces_per_row]
    # plyfile 1.1.5 writes the scalars of an element with a list property in native order even into a big-endian
    # file (its own reader then misreads them): big-endian faces get the list only
    scalar = byte_order != ">"
    fields = [("vertex_indices", object)] + ([("object_id", "i4")] if scalar else [])
    faces = np.empty(len(lists), dtype=fields)
    faces["vertex_indices"] = [np.array(x, dtype=np.int32) for x in lists]
    if scalar:
        faces["object_id"] = np.arange(len(lists)) * 7 - 3
    elements = [
        plyfile.PlyElement.describe(verts, "vertex"),
        plyfile.PlyElement.describe(
            faces, "face", val_types={"vertex_indices": "i4"}, len_types={"vertex_indices": "u1"}
        ),
    ]
    plyfile.PlyData(elements, text=text, byte_order=byte_order, comments=["made by plyfile"]).write(str(path))
    return verts, lists


@pytest.mark.parametrize(("text", "order"), [(False, "<"), (False, ">"), (True, "=")])
@pytest.mark.parametrize("rows", [[3] * 9, [4] * 5, [3, 4, 3, 5, 0, 3], []])
def test_reader_matches_plyfile(tmp_path: Path, text: bool, order: str, rows: list[int]) -> None:
    path = tmp_path / "m.ply"
    verts, lists = _write(path, rows, text, order)
    data = read_ply(path)
    assert data.format == ("ascii" if text else {"<": "binary_little_endian", ">": "binary_big_endian"}[order])
    assert "made by plyfile" in data.comments
    v = data["vertex"]
    for name in ("x", "y", "z", "red", "label", "s"):
        np.testing.assert_array_equal(v[name], verts[name], err_msg=name)
        assert v[name].dtype == verts[name].dtype
    face = data["face"]
    assert face.count == len(lists)
    flat, row_of = face.list_rows("vertex_indices")
    assert flat.tolist() == [i for x in lists for i in x]
    assert row_of.tolist() == [r for r, x in enumerate(lists) for _ in x]
    assert face.lengths["vertex_indices"].tolist() == [len(x) for x in lists]
    if lists and len(set(rows)) == 1:
        assert face["vertex_indices"].shape == (len(lists), rows[0])
    if order != ">":
        np.testing.assert_array_equal(face["object_id"], np.arange(len(lists)) * 7 - 3)


def test_reader_refuses_broken_files(tmp_path: Path) -> None:
    path = tmp_path / "m.ply"
    _write(path, [3, 3, 3], False, "<")
    raw = path.read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:-5])
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "cut.ply")
    (tmp_path / "not.ply").write_bytes(b"hello\n")
    with pytest.raises(PlyError, match="not a PLY"):
        read_ply(tmp_path / "not.ply")
    (tmp_path / "fmt.ply").write_bytes(b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(PlyError, match="format"):
        read_ply(tmp_path / "fmt.ply")
    (tmp_path / "prop.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n")
    with pytest.raises(PlyError, match="unsupported property"):
        read_ply(tmp_path / "prop.ply")
    (tmp_path / "short.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n")
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "short.ply")
    with pytest.raises(FileNotFoundError):
        read_ply(tmp_path / "missing.ply")
