"""The perception schedule's parts (o2vmap.semantic.schedule) against their plain reference and by their rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from o2vmap.geometry.incidence import incidence_cosines
from o2vmap.reference import novelty as ref
from o2vmap.semantic.schedule import (
    PERCEIVE_REASONS,
    SKIP_REASONS,
    Coverage,
    FrameView,
    NoveltyRule,
    ViewCoverage,
    decide,
    frame_view,
    novelty,
    pick_replacement,
)

W, H = 40, 30
K = np.array([[35.0, 0.0, (W - 1) / 2], [0.0, 35.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _random_depth(seed: int, holes: float = 0.1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    depth = 1.5 + 0.3 * np.sin(u / 7.0) + 0.2 * np.cos(v / 5.0) + 0.01 * rng.normal(size=(H, W))
    depth[rng.random((H, W)) < holes] = 0.0
    depth[0, :3] = np.nan
    depth[2, 5] = np.inf
    return depth.astype(np.float32)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_incidence_cosines_equal_the_reference(stride: int) -> None:
    for seed in range(3):
        depth = _random_depth(seed)
        fast = incidence_cosines(depth, K, stride=stride, depth_min=0.05, depth_max=1.9)
        slow = ref.incidence_cosines(depth, K, stride, 0.05, 1.9)
        assert fast.shape == slow.shape == (math.ceil(H / stride), math.ceil(W / stride))
        np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
        np.testing.assert_allclose(fast[~np.isnan(fast)], slow[~np.isnan(slow)], atol=1e-5)
        assert np.isnan(fast[0]).all() and np.isnan(fast[:, -1]).all()  # the border is unknown
        assert (~np.isnan(fast)).sum() > fast.size // 4  # most interior cells are known


def test_incidence_of_a_tilted_plane_is_its_angle() -> None:
    # a plane through (0, 0, 2) with normal n: z = 2 - (n_x x + n_y y) / n_z; the cosine at the image center
    # (ray = +z) is |n_z|
    for tilt_deg in (0.0, 30.0, 60.0, 80.0):
        t = math.radians(tilt_deg)
        n = np.array([math.sin(t), 0.0, math.cos(t)])
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        depth = (2.0 * n[2] / (n[0] * rx + n[1] * ry + n[2])).astype(np.float32)  # ray z-depth hitting the plane
        cos = incidence_cosines(depth, K)
        center = (H // 2, W // 2)
        ray = np.array([rx[center], ry[center], 1.0])
        expected = abs(ray @ n) / np.linalg.norm(ray)
        assert cos[center] == pytest.approx(expected, abs=1e-3), tilt_deg


def test_incidence_refuses_bad_input() -> None:
    with pytest.raises(TypeError, match="depth: expected a float"):
        incidence_cosines(np.ones((4, 4), np.uint16), K)
    with pytest.raises(ValueError, match="stride"):
        incidence_cosines(np.ones((H, W), np.float32), K, stride=0)
    with pytest.raises(ValueError, match="depth_min"):
        incidence_cosines(np.ones((H, W), np.float32), K, depth_min=2.0, depth_max=1.0)


def _pose(tx: float, yaw_deg: float = 0.0) -> np.ndarray:
    a = math.radians(yaw_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    pose[0, 3] = tx
    return pose


def test_frame_view_points_distances_and_cosines() -> None:
    depth = _random_depth(1)
    pose = _pose(0.4, 20.0)
    view = frame_view(depth, K, pose, stride=2, depth_min=0.05, depth_max=12.0)
    grid = incidence_cosines(depth, K, stride=2, depth_min=0.05, depth_max=12.0)
    measured = np.isfinite(depth[::2, ::2]) & (depth[::2, ::2] > 0.05)
    assert view.points.shape == (int(measured.sum()), 3) and view.cells == grid.size
    np.testing.assert_allclose(view.distance, np.linalg.norm(view.points - pose[:3, 3], axis=1), rtol=1e-5)
    np.testing.assert_array_equal(np.isnan(view.cosine), np.isnan(grid[measured]))
    np.testing.assert_allclose(view.cosine[~np.isnan(view.cosine)], grid[measured][~np.isnan(grid[measured])])


@pytest.mark.parametrize("seed", range(6))
def test_novelty_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rule = NoveltyRule(distance_ratio=float(rng.uniform(1.0, 3.0)), max_angle_deg=float(rng.uniform(40, 85)))
    n_ids = 50

    def observation(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ids = rng.integers(-1, n_ids, n)
        dist = rng.uniform(0.3, 4.0, n).astype(np.float32)
        cos = rng.uniform(0, 1, n).astype(np.float32)
        cos[rng.random(n) < 0.1] = np.nan
        return ids, dist, cos

    integrated = [observation(80) for _ in range(3)]
    pending = [observation(60) for _ in range(2)]
    coverage = Coverage()
    for obs in integrated:
        coverage.add(*obs)
    views = [ViewCoverage(*obs) for obs in pending]
    ids, dist, cos = observation(120)
    view = FrameView(np.zeros((ids.size, 3), np.float32), dist, cos, cells=150)
    fast = novelty(view, ids, [coverage, *views], rule)
    records = [ref.voxel_record(integrated), *(ref.voxel_record([obs]) for obs in pending)]
    slow = ref.novelty(ids, dist, cos, 150, records, rule.distance_ratio, rule.max_angle_deg)
    assert fast == pytest.approx(slow, abs=1e-12)
    # the record's lookups agree with the reference record
    rec_ids, rec_dist, rec_cos = ref.voxel_record(integrated)
    d, c = coverage.lookup(rec_ids)
    np.testing.assert_allclose(d, rec_dist, rtol=1e-6)
    np.testing.assert_allclose(c, rec_cos, rtol=1e-6)
    assert coverage.seen_voxels == rec_ids.size
    unseen = np.setdiff1d(np.arange(-1, n_ids + 5), rec_ids)
    d, c = coverage.lookup(unseen)
    assert np.isinf(d).all() and (c == 0).all()


def test_novelty_rules_new_far_and_grazing() -> None:
    rule = NoveltyRule(distance_ratio=2.0, max_angle_deg=60.0)  # cos 0.5
    coverage = Coverage()
    # voxel 0: seen close and square; 1: seen from 3 m; 2: seen at a grazing angle; 3: never
    coverage.add(np.array([0, 1, 2]), np.array([1.0, 3.0, 1.0]), np.array([1.0, 1.0, 0.2]))

    ids = np.array([0, 1, 2, 3, -1])
    dist = np.full(5, 1.0, np.float32)
    square = FrameView(np.zeros((5, 3), np.float32), dist, np.full(5, 0.9, np.float32), cells=10)
    assert novelty(square, ids, [coverage], rule) == pytest.approx(4 / 10)  # far, grazing, never, unallocated
    grazing = FrameView(np.zeros((5, 3), np.float32), dist, np.full(5, 0.3, np.float32), cells=10)
    assert novelty(grazing, ids, [coverage], rule) == pytest.approx(3 / 10)  # no better angle for voxel 2
    farther = FrameView(np.zeros((5, 3), np.float32), np.full(5, 1.6, np.float32), square.cosine, cells=10)
    assert novelty(farther, ids, [coverage], rule) == pytest.approx(3 / 10)  # 3 m <= 2 x 1.6 m: close enough
    empty = FrameView(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32), cells=10)
    assert novelty(empty, np.zeros(0, np.int64), [coverage], rule) is None


def test_coverage_from_a_map_holds_its_observed_voxels() -> None:
    from o2vmap import _core

    voxel_map = _core.VoxelMap(feature_dim=4, max_depth=0, num_scales=1)
    assert Coverage.from_map(voxel_map).seen_voxels == 0
    points = np.array([[0.05, 0.05, 1.0], [1.05, 0.05, 1.0], [2.05, 0.05, 1.0]], np.float32)
    voxel_map.allocate_points(points)
    labels = np.array([[0, 0, -1]], np.int32)  # the third voxel is allocated but never observed
    voxel_map.integrate_points(points, labels, np.eye(4, dtype=np.float32)[:1], np.ones(1, np.float32), 0)
    coverage = Coverage.from_map(voxel_map)
    ids = voxel_map.base_of_points(points)
    d, _ = coverage.lookup(ids)
    assert d.tolist() == [0.0, 0.0, math.inf]


def test_decisions() -> None:
    rule = NoveltyRule(threshold=0.3, min_gap=3, max_gap=10)
    assert decide("every", 0, None, None, 5, rule).reason == "every"
    assert decide("every", 10, 5, 0.0, 5, rule).perceive
    assert decide("every", 11, 1, 1.0, 5, rule).reason == "not_every"
    cases = [
        (None, None, "no_depth"),
        (None, 0.0, "first"),
        (2, 0.9, "min_gap"),
        (3, 0.3, "novel"),
        (9, 0.29, "seen"),
        (10, 0.0, "max_gap"),
        (4, None, "no_depth"),
    ]
    for since, score, reason in cases:
        decision = decide("novelty", 20, since, score, 5, rule)
        assert decision.reason == reason, (since, score)
        assert decision.perceive == (reason in PERCEIVE_REASONS)
        assert reason in PERCEIVE_REASONS + SKIP_REASONS
    no_max = NoveltyRule(threshold=0.3, min_gap=1, max_gap=0)
    assert decide("novelty", 500, 400, 0.0, 5, no_max).reason == "seen"


def test_replacement_picks_the_biggest_gain() -> None:
    assert pick_replacement([], []) is None
    assert pick_replacement([0.5], [0.5]) is None  # no more than the waiting frame: not replaced
    assert pick_replacement([0.6], [0.5]) == 0
    assert pick_replacement([0.6, 0.9], [0.5, 0.2]) == 1
    assert pick_replacement([0.1, 0.2], [0.5, 0.3]) is None
