"""The viewer's plain-array logic (o2vmap.viz.scene_data) and the view command's argument errors; no browser."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from o2vmap import cli
from o2vmap.semantic.queries import InstanceHit
from o2vmap.viz.scene_data import (
    QueryView,
    box_edges,
    estimate_up,
    height_colors,
    hits_markdown,
    relevance_at,
    relevance_colors,
)


def test_box_edges_are_the_12_axis_aligned_edges() -> None:
    lo = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    hi = np.array([[1.0, 2.0, 3.0], [1.5, 2.5, 4.0]])
    edges = box_edges(lo, hi)
    assert edges.shape == (24, 2, 3) and edges.dtype == np.float32
    for b in range(2):
        seg = edges[12 * b : 12 * (b + 1)]
        delta = np.abs(seg[:, 1] - seg[:, 0])
        assert np.all((delta > 0).sum(axis=1) == 1)  # each edge runs along one axis
        assert np.allclose(np.sort(delta.max(axis=1)), np.sort(np.repeat(hi[b] - lo[b], 4)))  # 4 edges per axis
        corners = {tuple(p) for p in seg.reshape(-1, 3).tolist()}
        assert len(corners) == 8
        assert all(np.all((np.array(c) == lo[b]) | (np.array(c) == hi[b])) for c in corners)
    assert box_edges(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 2, 3)
    with pytest.raises(ValueError, match="box_min"):
        box_edges(np.zeros((2, 3)), np.zeros((3, 3)))


def test_relevance_at_looks_up_by_leaf_id() -> None:
    ids = np.array([7, 2, 5])  # any order
    rel = np.array([0.7, 0.2, 0.5], np.float32)
    out = relevance_at(ids, rel, np.array([5, -1, 2, 9, 7]))
    assert out.dtype == np.float32
    assert np.allclose(out, [0.5, 0.0, 0.2, 0.0, 0.7])
    assert relevance_at(np.zeros(0, np.int64), np.zeros(0), np.array([1, 2])).tolist() == [0.0, 0.0]


def test_relevance_colors_span_blue_to_red() -> None:
    colors = relevance_colors(np.array([0.0, 0.5, 0.75, 1.0]))
    assert colors.shape == (4, 3) and colors.dtype == np.uint8
    assert np.array_equal(colors[0], colors[1])  # at or below 0.5: the bottom of the scale
    assert colors[1, 2] > colors[1, 0]  # blue
    assert colors[3, 0] > colors[3, 2]  # red
    assert relevance_colors(np.zeros(0)).shape == (0, 3)


def test_height_colors_grow_with_height() -> None:
    points = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 1.0], [0.0, 3.0, 2.0]])
    gray = height_colors(points, np.array([0.0, 0.0, 1.0]))
    assert gray.shape == (3, 3) and np.all(gray[:, 0] == gray[:, 2])
    assert gray[0, 0] < gray[1, 0] < gray[2, 0]


def _camera(y_axis: list[float]) -> np.ndarray:
    """A pose whose camera y axis (image down) is ``y_axis``."""
    y = np.asarray(y_axis, np.float64)
    z = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    z = z - y * (z @ y)
    z /= np.linalg.norm(z)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    return pose


def test_estimate_up_from_cameras() -> None:
    assert estimate_up(np.stack([_camera([0.1, 0.0, -1.0]), _camera([0.0, 0.2, -1.0])])).tolist() == [0, 0, 1]
    assert estimate_up(_camera([0.0, -1.0, 0.0])[None]).tolist() == [0, 1, 0]
    assert estimate_up(np.zeros((0, 4, 4))).tolist() == [0, 0, 1]


def _hit(i: int, score: float) -> InstanceHit:
    c = np.array([0.1 * i, -0.2, 0.75], np.float32)
    return InstanceHit(id=i, score=score, centroid=c, extent_min=c - 0.05, extent_max=c + 0.05, relevancy=0.6)


def test_hits_markdown_lists_the_top_instances() -> None:
    view = QueryView("teddy `bear`", [_hit(3, 0.91), _hit(1, 0.4)], np.zeros(0, np.float32), np.zeros((0, 3)), None)
    text = hits_markdown(view)
    assert "Top instance: **3** (score 0.910)" in text
    assert "| 1 | 3 | 0.910 | (+0.30, -0.20, +0.75) |" in text and "| 2 | 1 | 0.400 |" in text
    assert "`teddy 'bear'`" in text  # backticks of the query cannot break the markup
    assert "no instances" in hits_markdown(QueryView("mug", [], np.zeros(0), np.zeros((0, 3)), None))
    assert "Type a query" in hits_markdown(None)


def test_view_argument_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["view", str(tmp_path), "--port", "70000"]) == 1
    assert "--port" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path), "--top-k", "0"]) == 1
    assert "--top-k" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path), "--query", " "]) == 1
    assert "--query" in capsys.readouterr().err


def test_view_without_viser_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    assert cli.main(["view", str(tmp_path)]) == 1
    assert "pip install 'o2vmap[viewer]'" in capsys.readouterr().err


def test_scene_data_of_a_map_without_field_or_instances() -> None:
    from types import SimpleNamespace

    from o2vmap import _core
    from o2vmap.viz.scene_data import build_scene_data

    voxel_map = _core.VoxelMap(voxel_size=0.16, feature_dim=8)
    voxel_map.allocate_points(np.array([[0.05, 0.05, 0.05], [0.05, 0.05, 0.6], [1.0, 0.05, 0.3]], np.float32))
    data = build_scene_data(SimpleNamespace(map=voxel_map, trainer=None))
    assert data.points.shape == (3, 3) and data.color_source == "height" and data.point_size == pytest.approx(0.16)
    assert data.colors[np.argmin(data.points[:, 2]), 0] < data.colors[np.argmax(data.points[:, 2]), 0]
    assert data.instance_ids.size == 0 and data.box_edges.shape == (0, 2, 3)
    assert data.poses.shape == (0, 4, 4) and data.mesh_vertices is None and data.up.tolist() == [0, 0, 1]
