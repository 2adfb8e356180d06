"""The octree / corner bindings against the numpy reference, and their argument checks."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap import _core
from o2vmap.reference.corners import CORNER_OFFSETS, ReferenceGrid


def _points(rng: np.random.Generator, n: int) -> np.ndarray:
    return (rng.normal(size=(n, 3)) * np.array([1.5, 1.0, 0.6])).astype(np.float32)


def test_allocation_and_corner_ids_match_reference() -> None:
    rng = np.random.default_rng(0)
    pts = _points(rng, 5000)
    m = _core.VoxelMap(voxel_size=0.16)
    added = m.allocate_points(pts)
    ref = ReferenceGrid(pts, 0.16)
    keys, centers, corner_ids = m.base_voxels()
    assert added == len(ref.keys) == m.num_base_voxels
    np.testing.assert_array_equal(keys, ref.keys)
    np.testing.assert_array_equal(corner_ids, ref.corner_ids)
    assert m.num_corners == ref.num_corners
    np.testing.assert_allclose(centers, (ref.keys + 0.5) * 0.16, atol=1e-6)
    # corner positions are the lattice points
    pos = m.corner_positions()
    np.testing.assert_allclose(pos[corner_ids], (keys[:, None, :] + CORNER_OFFSETS[None]) * np.float32(0.16), atol=1e-5)


def test_corner_lookup_matches_reference_and_interpolates_linear_functions() -> None:
    rng = np.random.default_rng(1)
    pts = _points(rng, 3000)
    m = _core.VoxelMap(voxel_size=0.1)
    m.allocate_points(pts[:2000])
    ref = ReferenceGrid(pts[:2000], 0.1)
    ids, w, valid = m.corner_lookup(pts)
    rids, rw, rvalid = ref.corner_lookup(pts)
    np.testing.assert_array_equal(valid, rvalid)
    assert valid[:2000].all() and not valid.all()
    np.testing.assert_array_equal(ids, rids)
    np.testing.assert_allclose(w, rw, atol=1e-6)
    np.testing.assert_allclose(w[valid].sum(axis=1), 1.0, atol=1e-5)
    assert (ids[~valid] == -1).all() and (w[~valid] == 0).all()
    coeff = np.array([0.3, -1.2, 2.0], dtype=np.float32)
    f_corner = m.corner_positions() @ coeff + 0.5
    interp = (w[valid] * f_corner[ids[valid]]).sum(axis=1)
    np.testing.assert_allclose(interp, pts[valid] @ coeff + 0.5, atol=1e-4)


def test_split_children_and_leaf_lookup() -> None:
    m = _core.VoxelMap(voxel_size=0.16, max_depth=1)
    pts = np.array([[0.01, 0.01, 0.01], [0.15, 0.01, 0.01], [0.01, 0.15, 0.15], [0.5, 0.5, 0.5]], dtype=np.float32)
    m.allocate_points(pts)
    root = int(m.leaf_of_points(pts[:1])[0])
    kids = m.split(root)
    assert list(kids) == list(range(m.num_nodes - 8, m.num_nodes))
    leaves = m.leaf_of_points(pts)
    assert leaves[0] == kids[0] and leaves[1] == kids[1] and leaves[2] == kids[6]
    assert m.num_leaves == 2 + 7
    centers, sizes, depths, bases, is_leaf = m.nodes()
    assert not is_leaf[root] and is_leaf[kids].all()
    np.testing.assert_allclose(sizes[kids], 0.08, atol=1e-7)
    assert (depths[kids] == 1).all() and (bases[kids] == bases[root]).all()
    np.testing.assert_allclose(centers[kids[7]], [0.12, 0.12, 0.12], atol=1e-6)
    np.testing.assert_array_equal(m.leaf_ids(), np.flatnonzero(is_leaf))
    with pytest.raises(ValueError, match="already split"):
        m.split(root)
    with pytest.raises(ValueError, match="max_depth"):
        m.split(int(kids[0]))
    with pytest.raises(KeyError):
        m.split(10_000)
    with pytest.raises(KeyError):
        m.split(-1)


def test_points_outside_and_non_finite() -> None:
    m = _core.VoxelMap()
    bad = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [1e30, 0, 0]], dtype=np.float32)
    assert m.allocate_points(bad) == 0
    ids, w, valid = m.corner_lookup(bad)
    assert not valid.any() and (ids == -1).all()
    assert (m.leaf_of_points(bad) == -1).all()
    empty = np.zeros((0, 3), dtype=np.float32)
    ids, w, valid = m.corner_lookup(empty)
    assert ids.shape == (0, 8) and w.shape == (0, 8) and valid.shape == (0,)


@pytest.mark.parametrize(
    ("arg", "exc", "match"),
    [
        (np.zeros((4, 3), dtype=np.float64), TypeError, "points: expected dtype float32"),
        (np.zeros((4, 2), dtype=np.float32), ValueError, r"points: expected shape \(N, 3\)"),
        (np.zeros((4, 3, 1), dtype=np.float32), ValueError, "points: expected shape"),
        (np.zeros((3, 4), dtype=np.float32).T, ValueError, "C-contiguous"),
        ([[0.0, 0.0, 0.0]], TypeError, "points: expected a numpy array"),
    ],
)
def test_bad_points_are_rejected(arg: object, exc: type[Exception], match: str) -> None:
    m = _core.VoxelMap()
    with pytest.raises(exc, match=match):
        m.corner_lookup(arg)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"voxel_size": 0.0}, "voxel_size"),
        ({"voxel_size": float("nan")}, "voxel_size"),
        ({"max_depth": 9}, "max_depth"),
        ({"feature_dim": 0}, "feature_dim"),
        ({"merge_threshold": 1.5}, "merge_threshold"),
        ({"feature_precision": "f8"}, "feature_precision"),
        ({"depth_min": 2.0, "depth_max": 1.0}, "depth_min"),
    ],
)
def test_bad_config_is_rejected(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _core.VoxelMap(**kwargs)  # type: ignore[arg-type]


def test_config_round_trips_and_threads() -> None:
    m = _core.VoxelMap(voxel_size=0.2, feature_dim=64, feature_precision="f32")
    again = _core.VoxelMap(**m.config)
    assert again.config == m.config
    assert m.config["voxel_size"] == 0.2
    _core.set_num_threads(1)
    assert _core.num_threads() == 1
    _core.set_num_threads(0)
    assert _core.num_threads() >= 1
    with pytest.raises(ValueError, match="n:"):
        _core.set_num_threads(10_000)


def _child_lookup(points: np.ndarray) -> int:
    m = _core.VoxelMap()
    m.allocate_points(points)
    _ids, _w, valid = m.corner_lookup(points)
    return int(valid.sum())


def test_core_works_in_a_forked_child_after_the_parent_used_the_pool() -> None:
    import multiprocessing as mp

    pts = np.random.default_rng(3).normal(size=(20_000, 3)).astype(np.float32)
    assert _child_lookup(pts) == len(pts)  # parent starts its thread pool
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        assert pool.apply_async(_child_lookup, (pts,)).get(timeout=60) == len(pts)
