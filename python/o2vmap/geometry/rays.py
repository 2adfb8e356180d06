"""World rays through pixels.

Camera rays use ``d_cam = K^-1 [u, v, 1]`` (z = 1 in the camera frame), so the ray parameter ``t`` equals the
z-depth and measured depth plugs in directly: the point of pixel ``(u, v)`` at depth ``z`` is ``o + z d``. Pixel
``(u, v)`` is the pixel whose center is at ``(u, v)`` (OpenCV).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from o2vmap.geometry.intrinsics import check_intrinsics
from o2vmap.geometry.pose import check_pose


def pixel_rays(
    pose: npt.ArrayLike, K: npt.ArrayLike, u: npt.ArrayLike, v: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """World rays through pixels ``(u, v)``, with the pose and intrinsics checked first.

    Args:
        pose: ``(4, 4)`` camera-to-world (OpenCV camera: x right, y down, z forward); checked with
            :func:`~o2vmap.geometry.check_pose`.
        K: ``(3, 3)`` intrinsics; checked with :func:`~o2vmap.geometry.check_intrinsics` (no image size here:
            callers that know it check it with the size first).
        u: ``(R,)`` pixel columns (float or int).
        v: ``(R,)`` pixel rows.

    Returns:
        ``(origins (R, 3) float32, directions (R, 3) float32)`` with ``t`` = z-depth along each direction.

    Example:
        >>> o, d = pixel_rays(np.eye(4), [[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]], [2.0, 12.0], [2.0, 2.0])
        >>> d.tolist()
        [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]
    """
    return camera_rays(check_pose(pose), check_intrinsics(K), u, v)


def camera_rays(
    T: npt.NDArray[np.float64], Km: npt.NDArray[np.float64], u: npt.ArrayLike, v: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """:func:`pixel_rays` for a pose and intrinsics that are already validated.

    ``T`` and ``Km`` come from :func:`~o2vmap.geometry.check_pose` and :func:`~o2vmap.geometry.check_intrinsics`
    (e.g. the field trainer's stored keyframes: no re-check on every batch).

    Args:
        T: ``(4, 4) float64`` camera-to-world.
        Km: ``(3, 3) float64`` intrinsics.
        u: ``(R,)`` pixel columns.
        v: ``(R,)`` pixel rows.

    Returns:
        ``(origins (R, 3) float32, directions (R, 3) float32)``.

    Raises:
        ValueError: ``u`` and ``v`` have different lengths.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if u.shape != v.shape:
        raise ValueError(f"u, v: expected equal lengths, got {u.shape} and {v.shape}")
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=1)
    dirs = d_cam @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], dirs.shape)
    return np.ascontiguousarray(origins, dtype=np.float32), np.ascontiguousarray(dirs, dtype=np.float32)
