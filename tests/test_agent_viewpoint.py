"""The object view pose of the agent tools (pure numpy, no map); look-at and view intrinsics: test_geometry_*."""

from __future__ import annotations

import math

import numpy as np
import pytest

from o2vmap.agent.viewpoint import MIN_VIEW_DISTANCE, VIEW_MARGIN, object_view_pose
from o2vmap.geometry import check_pose, look_at

K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
W, H = 64, 48


def _project(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    return np.stack([K[0, 0] * local[:, 0] / local[:, 2] + K[0, 2], K[1, 1] * local[:, 1] / local[:, 2] + K[1, 2]], 1)


def test_object_view_frames_the_box_from_the_closest_camera_that_sees_it() -> None:
    center = np.array([0.3, -0.2, 0.8])
    lo, hi = center - (0.2, 0.1, 0.15), center + (0.2, 0.1, 0.15)
    sees_far = look_at((3.0, 0.0, 1.5), center)
    sees_near = look_at((-1.5, -0.5, 1.4), center)
    closest_but_looks_away = look_at(center + (0.4, 0.0, 0.0), center + (1.4, 0.0, 0.0))
    poses = np.stack([sees_far, closest_but_looks_away, sees_near])
    pose, index = object_view_pose(center, lo, hi, K, W, H, poses)
    assert index == 2
    check_pose(pose)
    offset = pose[:3, 3] - center
    reference = sees_near[:3, 3] - center
    assert np.allclose(offset / np.linalg.norm(offset), reference / np.linalg.norm(reference))
    radius = 0.5 * np.linalg.norm(hi - lo)
    half_fov = min(math.atan(0.5 * W / K[0, 0]), math.atan(0.5 * H / K[1, 1]))
    assert np.isclose(np.linalg.norm(offset), max(VIEW_MARGIN * radius / math.sin(half_fov), MIN_VIEW_DISTANCE))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv = _project(pose, corners)
    assert np.all((uv >= 0) & (uv <= (W - 1, H - 1)))
    assert np.allclose(_project(pose, center[None]), [[K[0, 2], K[1, 2]]])


def test_object_view_without_cameras_and_for_a_point() -> None:
    center = np.array([1.0, 2.0, 0.5])
    pose, index = object_view_pose(center, center, center, K, W, H, None)
    assert index is None
    check_pose(pose)
    assert np.isclose(np.linalg.norm(pose[:3, 3] - center), MIN_VIEW_DISTANCE)
    assert pose[2, 3] > center[2] and np.dot(pose[:3, 1], (0.0, 0.0, 1.0)) < 0  # from above, upright


def test_object_view_prefers_the_cameras_of_the_frames_it_was_seen_in() -> None:
    center = np.array([0.3, -0.2, 0.8])
    lo, hi = center - 0.1, center + 0.1
    near = look_at((-1.0, -0.5, 1.2), center)  # closest, sees it, but outside the object's frames
    far = look_at((3.0, 0.0, 1.5), center)  # sees it, one of the object's frames
    away = look_at(center + (0.3, 0.0, 0.0), center + (1.3, 0.0, 0.0))  # one of its frames, looks away
    poses = np.stack([near, far, away])
    assert object_view_pose(center, lo, hi, K, W, H, poses)[1] == 0  # no preference: the closest that sees it
    assert object_view_pose(center, lo, hi, K, W, H, poses, np.array([False, True, True]))[1] == 1
    # none of its frames sees it: the closest camera that does; no camera sees it: the closest of its frames
    assert object_view_pose(center, lo, hi, K, W, H, poses, np.array([False, False, True]))[1] == 0
    blind = np.stack([away, look_at((0.0, 5.0, 0.0), (0.0, 9.0, 0.0))])
    assert object_view_pose(center, lo, hi, K, W, H, blind, np.array([False, True]))[1] == 1
    with pytest.raises(ValueError, match="seen_in"):
        object_view_pose(center, lo, hi, K, W, H, poses, np.array([True, False]))
