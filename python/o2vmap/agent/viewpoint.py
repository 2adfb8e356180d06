"""A camera pose for the agent tools that frames one object of the map.

Poses are camera-to-world ``(4, 4)`` matrices in the OpenCV camera convention (x right, y down, z forward), as
everywhere in o2vmap; look-at poses, the pose rule and view intrinsics live in :mod:`o2vmap.geometry`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from o2vmap.geometry import check_intrinsics, check_vector3, look_at

VIEW_MARGIN = 1.4
"""The framed object's bounding sphere fills ``1 / VIEW_MARGIN`` of the narrower half field of view."""
MIN_VIEW_DISTANCE = 0.3
"""Closest distance (meters) of an object view's camera to the object's centroid."""
MIN_OBJECT_RADIUS = 0.05
"""Radius (meters) used for objects whose box is smaller (a point-like instance still gets a sensible view)."""


def object_view_pose(
    centroid: Sequence[float],
    extent_min: Sequence[float],
    extent_max: Sequence[float],
    intrinsics_matrix: np.ndarray,
    width: int,
    height: int,
    camera_poses: np.ndarray | None = None,
    seen_in: np.ndarray | None = None,
) -> tuple[np.ndarray, int | None]:
    """A camera pose that looks at an object's centroid and frames its box.

    Direction: from the closest recorded camera whose image contains the centroid (in front of it and inside its
    image; there is no occlusion test), preferring the cameras ``seen_in`` (the frames the object was seen in):
    first those of ``seen_in`` that contain the centroid, then any that contains it, then the closest of
    ``seen_in``, then the closest of all; without recorded cameras, from above and to the side (``-y`` and ``+z``
    of the world, 45 degrees). The chosen camera's own image-up (``-y`` axis) stays up.
    Distance: the box's bounding sphere (radius at least :data:`MIN_OBJECT_RADIUS`) fits the narrower half field
    of view with :data:`VIEW_MARGIN`, and at least :data:`MIN_VIEW_DISTANCE`.

    Args:
        centroid: ``(3,)`` the object's centroid (world, meters).
        extent_min: ``(3,)`` lower corner of its box.
        extent_max: ``(3,)`` upper corner.
        intrinsics_matrix: ``(3, 3)`` camera matrix of the view to render.
        width: View width in pixels.
        height: View height in pixels.
        camera_poses: ``(N, 4, 4)`` recorded camera-to-world poses, or None.
        seen_in: ``(N,)`` bool, the cameras of the frames the object was seen in; None: no preference.

    Returns:
        ``(pose, index)``: the float64 ``(4, 4)`` pose and the index of the recorded camera whose direction was
        used (None without recorded cameras).

    Raises:
        ValueError: ``seen_in`` has not one entry per camera pose, or intrinsics that fail
            :func:`~o2vmap.geometry.check_intrinsics` for the view's size.
    """
    center = check_vector3(centroid, "centroid")
    diagonal = check_vector3(extent_max, "extent_max") - check_vector3(extent_min, "extent_min")
    radius = max(0.5 * float(np.linalg.norm(diagonal)), MIN_OBJECT_RADIUS)
    K = check_intrinsics(intrinsics_matrix, width, height, "intrinsics_matrix")
    half_fov = min(math.atan(0.5 * width / K[0, 0]), math.atan(0.5 * height / K[1, 1]))
    distance = max(VIEW_MARGIN * radius / math.sin(half_fov), MIN_VIEW_DISTANCE)
    index = _reference_camera(center, K, width, height, camera_poses, seen_in)
    if index is None:
        direction = np.array([0.0, -1.0, 1.0]) / math.sqrt(2.0)
        up = np.array([0.0, 0.0, 1.0])
    else:
        reference = np.asarray(camera_poses, dtype=np.float64)[index]
        offset = reference[:3, 3] - center
        norm = float(np.linalg.norm(offset))
        direction = offset / norm if norm > 1e-6 else -reference[:3, 2]
        up = -reference[:3, 1]
    return look_at(center + distance * direction, center, up), index


def _reference_camera(
    center: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    camera_poses: np.ndarray | None,
    seen_in: np.ndarray | None = None,
) -> int | None:
    """Index of the camera :func:`object_view_pose` looks from (None without cameras)."""
    if camera_poses is None or len(camera_poses) == 0:
        return None
    poses = np.asarray(camera_poses, dtype=np.float64).reshape(-1, 4, 4)
    preferred = np.ones(len(poses), bool) if seen_in is None else np.asarray(seen_in, bool).reshape(-1)
    if preferred.shape != (len(poses),):
        raise ValueError(f"seen_in: expected {len(poses)} flags (one per camera pose), got {preferred.shape[0]}")
    distances = np.linalg.norm(poses[:, :3, 3] - center, axis=1)
    local = np.einsum("nji,nj->ni", poses[:, :3, :3], center - poses[:, :3, 3])  # R^T (c - t)
    z = local[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * local[:, 0] / z + K[0, 2]
        v = K[1, 1] * local[:, 1] / z + K[1, 2]
    sees = (z > 1e-6) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    for candidates in (sees & preferred, sees, preferred, np.ones(len(poses), bool)):
        if candidates.any():
            pool = np.flatnonzero(candidates)
            return int(pool[np.argmin(distances[pool])])
    return None  # unreachable: the last pool holds every camera
