"""Pixel and camera rays against a per-pixel K^-1 reference."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap.geometry import camera_rays, look_at, pixel_rays

K = np.array([[100.0, 0.0, 50.0], [0.0, 90.0, 40.0], [0.0, 0.0, 1.0]])


def test_pixel_rays_match_a_per_pixel_loop() -> None:
    pose = look_at((1.0, 2.0, 3.0), (0.0, 0.5, 0.0))
    u = np.array([0, 50, 70, 99.5, 3.25])
    v = np.array([0, 40, 10, 79.0, 60.0])
    origins, directions = pixel_rays(pose, K, u, v)
    k_inv = np.linalg.inv(K)
    for i in range(len(u)):
        camera = k_inv @ np.array([u[i], v[i], 1.0])
        np.testing.assert_allclose(directions[i], pose[:3, :3] @ camera, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(origins[i], pose[:3, 3], rtol=1e-7)
    assert origins.dtype == directions.dtype == np.float32
    assert origins.flags.c_contiguous and directions.flags.c_contiguous
    # t is the z-depth: the camera-frame direction has z = 1
    np.testing.assert_allclose((directions.astype(np.float64) @ pose[:3, :3])[:, 2], 1.0, atol=1e-6)
    np.testing.assert_array_equal(camera_rays(pose, K, u, v)[1], directions)


def test_pixel_rays_check_pose_and_intrinsics() -> None:
    with pytest.raises(ValueError, match="^pose: not a rigid transform"):
        pixel_rays(np.diag([3.0, 3.0, 3.0, 1.0]), K, [0], [0])
    with pytest.raises(ValueError, match="^pose: expected finite"):
        pixel_rays(np.full((4, 4), np.nan), K, [0], [0])
    with pytest.raises(ValueError, match="^K: "):
        pixel_rays(np.eye(4), -K, [0], [0])
    with pytest.raises(ValueError, match="u, v"):
        pixel_rays(np.eye(4), K, [0, 1], [0])
