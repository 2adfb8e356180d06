"""The core's memory budget (``max_leaves``, ``max_feature_bytes``): a long run stays within it, says so in the stats,
and keeps the most useful part (nearest voxels first); a budget that is never reached changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.config import CoreConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.semantic.integrate import SemanticObservation, integrate_observation

D = 16
H, W = 60, 80
K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])


def _look(angle: float, height: float) -> np.ndarray:
    """A camera at the room's center turning about the vertical (world z up, camera z forward)."""
    c, s = np.cos(angle), np.sin(angle)
    forward, right = np.array([c, s, 0.0]), np.array([s, -c, 0.0])
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = [0.0, 0.0, height]
    return pose


def _frames(n: int, seed: int = 0):
    """A long turn inside a room: walls 1.5-4 m away, 8 overlapping masks per frame with drifting features."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(8, D))
    v, u = np.mgrid[0:H, 0:W]
    for i in range(n):
        angle = 0.35 * i
        depth = (1.5 + 2.5 * (0.5 + 0.5 * np.sin(angle + u / 40.0)) + 0.01 * v).astype(np.float32)
        masks = np.stack([(u // 20 == j % 4) & (v // 30 == j // 4) for j in range(8)])
        masks[1] |= masks[2]  # overlaps: a pixel in several masks
        features = (base + rng.normal(0, 0.3, base.shape)).astype(np.float32)
        obs = SemanticObservation(
            MaskSet.from_masks(masks, rng.uniform(0.2, 1, 8).astype(np.float32)), features, np.ones(8, np.float32)
        )
        yield depth, _look(angle, 1.2 + 0.05 * i), obs, i


def _config(**budget: int | None) -> dict:
    return dict(voxel_size=0.2, feature_dim=D, split_min_pixels=2, split_threshold=0.7, instance_min_points=5, **budget)


def _run(vm: VoxelMap, frames: int) -> list[dict]:
    """A mapper-like loop: the field allocates from depth, then the semantic frame is integrated."""
    log = []
    for depth, pose, obs, i in _frames(frames):
        rays = np.linalg.inv(K) @ np.stack([*np.mgrid[0:H:4, 0:W:4][::-1].reshape(2, -1), np.ones(300)])
        points = (pose[:3, :3] @ (rays * depth[::4, ::4].ravel()) + pose[:3, 3:4]).T
        vm.allocate_points(np.ascontiguousarray(points, np.float32), np.float32(pose[:3, 3]))
        stats, _ = integrate_observation(vm, depth, K, pose, obs, i, point_stride=2)
        log.append(stats)
    return log


def test_a_long_run_keeps_num_leaves_within_max_leaves() -> None:
    free = VoxelMap(**_config())
    _run(free, 40)
    limit = free.num_leaves // 3
    assert limit > 100
    vm = VoxelMap(**_config(max_leaves=limit))
    leaves = []
    for depth, pose, obs, i in _frames(40):
        stats, _ = integrate_observation(vm, depth, K, pose, obs, i)
        leaves.append(vm.num_leaves)
        assert vm.num_leaves <= limit, f"frame {i}: {vm.num_leaves} leaves > {limit}"
        assert stats["budget_reached"] == (
            stats["budget_refused_voxels"] + stats["budget_refused_splits"] + stats["budget_refused_votes"] > 0
        )
    assert max(leaves) > 0.9 * limit  # the budget is used, not avoided
    assert vm.budget()["full"] or vm.budget()["leaves"] > limit - 7
    # and with the field's allocation in the loop too
    vm = VoxelMap(**_config(max_leaves=limit))
    log = _run(vm, 40)
    assert vm.num_leaves <= limit
    assert any(s["budget_reached"] for s in log) and sum(s["budget_refused_voxels"] for s in log) > 0
    assert all(s["pixels_used"] + s["budget_refused_points"] + _rejected(s) == s["pixels_total"] for s in log)


def _rejected(stats: dict) -> int:
    return stats["rejected_invalid"] + stats["rejected_nonpositive"] + stats["rejected_out_of_range"]


def test_a_feature_budget_bounds_the_stored_features() -> None:
    limit = 200_000
    vm = VoxelMap(**_config(max_feature_bytes=limit))
    log = _run(vm, 40)
    budget = vm.budget()
    assert budget["feature_bytes"] <= limit and budget["max_feature_bytes"] == limit
    assert sum(s["budget_refused_votes"] for s in log) > 0
    memory = vm.memory_bytes()
    assert memory["feature_bytes"] == budget["feature_bytes"] and memory["queues"] >= memory["feature_bytes"] * 0.9


def test_an_unreached_budget_changes_nothing() -> None:
    free, roomy = VoxelMap(**_config()), VoxelMap(**_config(max_leaves=10**9, max_feature_bytes=10**12))
    log_free, log_roomy = _run(free, 12), _run(roomy, 12)
    assert log_free == log_roomy and not any(s["budget_reached"] for s in log_roomy)
    assert free.to_bytes() == roomy.to_bytes()


def test_nearest_voxels_are_kept() -> None:
    vm = VoxelMap(voxel_size=1.0, feature_dim=D, max_leaves=2)
    points = np.array([[9.5, 0.5, 0.5], [1.5, 0.5, 0.5], [5.5, 0.5, 0.5], [0.5, 0.5, 0.5]], np.float32)
    assert vm.allocate_points(points, np.zeros(3, np.float32)) == 2
    assert (vm.base_of_points(points) >= 0).tolist() == [False, True, False, True]
    vm = VoxelMap(voxel_size=1.0, feature_dim=D, max_leaves=2)
    assert vm.allocate_points(points) == 2  # no camera: the first ones
    assert (vm.base_of_points(points) >= 0).tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match="budget"):
        vm.split(0)


def test_budget_is_a_runtime_setting() -> None:
    vm = VoxelMap(**_config(max_leaves=50, max_feature_bytes=0))  # 0 = unbounded
    assert vm.config["max_leaves"] == 50 and vm.config["max_feature_bytes"] is None
    assert VoxelMap(**vm.config).config == vm.config
    _run(vm, 3)
    back = VoxelMap.from_bytes(vm.to_bytes())  # not saved with the map: a loaded map is unbounded
    assert back.config["max_leaves"] is None
    back.set_budget(max_leaves=50)
    assert back.budget() == vm.budget()
    back.set_budget()
    assert back.budget()["max_leaves"] is None


def test_core_config_carries_the_budget() -> None:
    cfg = CoreConfig(max_leaves=1000, max_feature_bytes=10**6)
    fields = {k: v for k, v in vars(cfg).items()}
    vm = VoxelMap(feature_dim=D, **fields)
    assert vm.budget()["max_leaves"] == 1000 and vm.budget()["max_feature_bytes"] == 10**6
    assert CoreConfig().max_leaves is None and CoreConfig().max_feature_bytes is None
