"""Camera poses for the agent tools: look-at, rigid-pose checks, and a view that frames one object.

Poses are camera-to-world ``(4, 4)`` matrices in the OpenCV camera convention (x right, y down, z forward), as
everywhere in o2vmap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from o2vmap.datasets.intrinsics import Intrinsics

RIGID_TOLERANCE = 1e-3
"""Largest entry of ``|R^T R - I|`` and of ``|det R - 1|`` accepted for a rigid pose."""
VIEW_MARGIN = 1.4
"""The framed object's bounding sphere fills ``1 / VIEW_MARGIN`` of the narrower half field of view."""
MIN_VIEW_DISTANCE = 0.3
"""Closest distance (meters) of an object view's camera to the object's centroid."""
MIN_OBJECT_RADIUS = 0.05
"""Radius (meters) used for objects whose box is smaller (a point-like instance still gets a sensible view)."""


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera) at ``eye`` looking at ``target``, image "up" along ``up``.

    When ``up`` is (nearly) parallel to the viewing direction (or zero), +z or else +y is used instead, so every
    ``eye != target`` gives a valid pose.

    Args:
        eye: ``(3,)`` camera centre (world, meters).
        target: ``(3,)`` point the optical axis passes through.
        up: ``(3,)`` world direction that should point up in the image (default +z).

    Returns:
        float64 ``(4, 4)`` rigid pose.

    Raises:
        ValueError: ``eye`` equals ``target``, or an input is not three finite numbers (named).

    Example:
        >>> pose = look_at([2.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        >>> pose[:3, 2].round(6).tolist()  # the camera looks along -x
        [-1.0, 0.0, 0.0]
    """
    eye_v = _vector3(eye, "eye")
    target_v = _vector3(target, "target")
    up_v = _vector3(up, "up")
    forward = target_v - eye_v
    length = float(np.linalg.norm(forward))
    if length < 1e-9:
        raise ValueError("eye: equals target (no viewing direction)")
    forward /= length
    right = np.zeros(3)
    for candidate in (up_v, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])):
        scale = float(np.linalg.norm(candidate))
        right = np.cross(forward, candidate / scale) if scale > 1e-12 else right
        if float(np.linalg.norm(right)) > 1e-3:
            break
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye_v
    return pose


def view_intrinsics(camera: Intrinsics, width: int, height: int) -> Intrinsics:
    """The camera of a ``width`` x ``height`` view of a recorded camera: one focal scale, centered crop.

    Both focal lengths are scaled by the same ``s = max(width / W, height / H)`` (``W x H``: the recorded camera),
    so the ``fx / fy`` ratio is kept and round things stay round whatever the requested aspect ratio; the view is the
    centered crop of the scaled camera image, so it never sees wider than the recorded camera on either axis. The
    principal point is scaled with the pixel-centre convention and shifted by the crop, so a centered one stays
    centered (``cx = (width - 1) / 2``).

    Args:
        camera: The recorded camera.
        width: View width in pixels.
        height: View height in pixels.

    Returns:
        The view's intrinsics.

    Raises:
        ValueError: A side < 1 (named).

    Example:
        >>> view = view_intrinsics(Intrinsics(320, 240, 277.0, 277.0, 159.5, 119.5), 320, 320)
        >>> [round(v, 2) for v in (view.fx, view.fy, view.cx, view.cy)]  # 320x240 -> 320x320: s = 4/3
        [369.33, 369.33, 159.5, 159.5]
    """
    for name, side in (("width", width), ("height", height)):
        if int(side) < 1:
            raise ValueError(f"{name}: expected a positive number of pixels, got {side}")
    scale = max(width / camera.width, height / camera.height)
    # scaled pixel-centre principal point, minus the offset of the centered crop
    cx = (camera.cx + 0.5) * scale - 0.5 - 0.5 * (camera.width * scale - width)
    cy = (camera.cy + 0.5) * scale - 0.5 - 0.5 * (camera.height * scale - height)
    return Intrinsics(int(width), int(height), camera.fx * scale, camera.fy * scale, cx, cy)


def check_rigid_pose(pose: object, name: str = "pose") -> np.ndarray:
    """A camera-to-world pose as float64 ``(4, 4)``, checked to be a finite rigid transform.

    Args:
        pose: 4x4 nested sequence (or 16 numbers, row-major).
        name: Argument name used in error messages.

    Returns:
        The pose.

    Raises:
        ValueError: Not 16 finite numbers, last row not ``[0, 0, 0, 1]``, or the rotation is not orthonormal with
            determinant +1 (the message names ``name`` and says which).
    """
    try:
        values = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 4x4 matrix of numbers ({exc})") from exc
    if values.shape == (16,):
        values = values.reshape(4, 4)
    if values.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix (4 rows of 4 numbers), got shape {list(values.shape)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name}: expected finite numbers (no NaN or infinity)")
    if not np.allclose(values[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{name}: the last row must be [0, 0, 0, 1], got {values[3].tolist()}")
    rotation = values[:3, :3]
    orthonormal_error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    determinant = float(np.linalg.det(rotation))
    if orthonormal_error > RIGID_TOLERANCE or abs(determinant - 1.0) > RIGID_TOLERANCE:
        raise ValueError(
            f"{name}: not a rigid transform (the rotation must be orthonormal with determinant +1; "
            f"max |R^T R - I| = {orthonormal_error:.3g}, det R = {determinant:.3g})"
        )
    return values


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
        ValueError: ``seen_in`` has not one entry per camera pose.
    """
    center = _vector3(centroid, "centroid")
    diagonal = _vector3(extent_max, "extent_max") - _vector3(extent_min, "extent_min")
    radius = max(0.5 * float(np.linalg.norm(diagonal)), MIN_OBJECT_RADIUS)
    K = np.asarray(intrinsics_matrix, dtype=np.float64)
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


def _vector3(values: Sequence[float], name: str) -> np.ndarray:
    """Three finite numbers as a float64 ``(3,)`` copy; ValueError naming ``name`` otherwise."""
    vector = np.asarray(values, dtype=np.float64).reshape(-1)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"{name}: expected 3 finite numbers, got {np.asarray(values).tolist()}")
    return vector.copy()
