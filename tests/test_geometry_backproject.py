"""Back-projection of depth against a per-pixel loop on tiny images."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap.geometry import backproject_depth, look_at


def _reference(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, stride: int, lo: float, hi: float) -> tuple:
    points, pixels = [], []
    h, w = depth.shape
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            z = float(depth[v, u])
            if not (np.isfinite(z) and z > 0 and lo <= z <= hi):
                continue
            camera = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, 1.0])
            points.append((pose @ camera)[:3])
            pixels.append(v * w + u)
    return np.array(points, np.float64).reshape(-1, 3), np.array(pixels, np.int64)


@pytest.mark.parametrize(("stride", "lo", "hi"), [(1, 0.0, np.inf), (2, 0.5, 3.0), (3, 0.05, 12.0)])
def test_backproject_depth_matches_a_per_pixel_loop(stride: int, lo: float, hi: float) -> None:
    rng = np.random.default_rng(7)
    h, w = 7, 9
    depth = rng.uniform(0.1, 4.0, (h, w)).astype(np.float32)
    depth[0, 0], depth[1, 2], depth[2, 4], depth[3, 3], depth[4, 6] = 0.0, np.nan, np.inf, -1.0, -np.inf
    K = np.array([[8.0, 0.0, 4.2], [0.0, 7.5, 3.1], [0.0, 0.0, 1.0]])
    pose = look_at((0.3, -1.0, 1.2), (0.0, 0.5, 0.2))
    points, pixels = backproject_depth(depth, K, pose, stride=stride, depth_min=lo, depth_max=hi)
    ref_points, ref_pixels = _reference(depth, K, pose, stride, lo, hi)
    assert points.dtype == np.float32 and pixels.dtype == np.int64 and points.flags.c_contiguous
    np.testing.assert_array_equal(pixels, ref_pixels)
    np.testing.assert_allclose(points, ref_points, rtol=1e-6, atol=1e-6)
    assert len(pixels) > 0


def test_backproject_center_pixel_and_empty_frames() -> None:
    depth = np.zeros((3, 3), np.float32)
    depth[1, 1] = 2.0
    k = np.array([[1.0, 0, 1.0], [0, 1.0, 1.0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    points, pixels = backproject_depth(depth, k, pose)
    assert pixels.tolist() == [4]
    np.testing.assert_allclose(points, [[1.0, 2.0, 5.0]])
    points, pixels = backproject_depth(np.zeros((3, 3), np.float32), k, pose)
    assert points.shape == (0, 3) and pixels.shape == (0,)


def test_backproject_depth_names_bad_input() -> None:
    k = np.array([[4.0, 0, 2.0], [0, 4.0, 2.0], [0, 0, 1]])
    depth = np.ones((4, 4), np.float32)
    with pytest.raises(TypeError, match="depth"):
        backproject_depth(np.ones((4, 4), np.uint16), k, np.eye(4))  # raw sensor units, not meters
    with pytest.raises(ValueError, match="depth"):
        backproject_depth(np.ones(4, np.float32), k, np.eye(4))
    with pytest.raises(ValueError, match="stride"):
        backproject_depth(depth, k, np.eye(4), stride=0)
    with pytest.raises(ValueError, match="depth_min"):
        backproject_depth(depth, k, np.eye(4), depth_min=2.0, depth_max=1.0)
    with pytest.raises(ValueError, match="^pose: not a rigid transform"):
        backproject_depth(depth, k, np.diag([3.0, 3.0, 3.0, 1.0]))
    with pytest.raises(ValueError, match="^K: fx = 1e-30"):
        backproject_depth(depth, np.diag([1e-30, 1e-30, 1.0]), np.eye(4))
