"""How squarely a depth image's pixels see their surface: the cosine between each viewing ray and the normal."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from o2vmap.geometry.backproject import check_depth_grid_args
from o2vmap.geometry.intrinsics import check_intrinsics


def incidence_cosines(
    depth: npt.NDArray[np.floating],
    K: npt.ArrayLike,
    *,
    stride: int = 1,
    depth_min: float = 0.0,
    depth_max: float = math.inf,
) -> npt.NDArray[np.float32]:
    """``|cos|`` of the angle between the viewing ray and the surface normal, on the ``stride`` pixel grid.

    The grid is the one of :func:`~o2vmap.geometry.backproject_depth` (``u % stride == 0`` and ``v % stride ==
    0``): cell ``(i, j)`` is pixel ``(u, v) = (j * stride, i * stride)``. The normal of a cell is the cross product
    of the central differences of the back-projected camera-frame points of its four grid neighbours (left /
    right, up / down); 1 means the surface faces the camera, 0 that the ray grazes it. A cell whose depth or one
    of its four neighbours' is not measured (0, negative, non-finite or outside ``[depth_min, depth_max]``), and
    the cells of the grid's border, get NaN (unknown).

    Args:
        depth: ``(H, W)`` float depth along the optical axis, meters.
        K: ``(3, 3)`` pinhole intrinsics of the image (checked against its size).
        stride: Grid step in pixels (>= 1).
        depth_min: Nearest depth taken as measured, meters (>= 0).
        depth_max: Farthest depth taken as measured (> ``depth_min``; may be infinite).

    Returns:
        ``(ceil(H / stride), ceil(W / stride))`` float32 in ``[0, 1]`` or NaN.

    Raises:
        TypeError: ``depth`` is not a float array.
        ValueError: ``depth`` is not a non-empty 2-D array, a bad ``stride`` or depth range, or intrinsics that
            fail their check (named).

    Example:
        >>> K = [[100.0, 0, 2.0], [0, 100.0, 2.0], [0, 0, 1]]
        >>> wall = np.full((5, 5), 2.0, np.float32)  # a plane facing the camera
        >>> float(incidence_cosines(wall, K)[2, 2])
        1.0
    """
    stride, depth_min, depth_max = check_depth_grid_args(depth, stride, depth_min, depth_max)
    height, width = depth.shape
    k = check_intrinsics(K, width, height)
    s = stride
    z = depth[::s, ::s].astype(np.float64)
    with np.errstate(invalid="ignore"):
        measured = np.isfinite(z) & (z > 0) & (z >= depth_min) & (z <= depth_max)
    z = np.where(measured, z, np.nan)
    rows, cols = z.shape
    u = np.arange(cols, dtype=np.float64) * s
    v = np.arange(rows, dtype=np.float64) * s
    points = np.empty((rows, cols, 3), np.float64)
    points[..., 0] = (u[None, :] - k[0, 2]) / k[0, 0] * z
    points[..., 1] = (v[:, None] - k[1, 2]) / k[1, 1] * z
    points[..., 2] = z
    out = np.full((rows, cols), np.nan, np.float32)
    if rows < 3 or cols < 3:
        return out
    du = points[1:-1, 2:] - points[1:-1, :-2]
    dv = points[2:, 1:-1] - points[:-2, 1:-1]
    normal = np.cross(du, dv)
    ray = points[1:-1, 1:-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.einsum("ijk,ijk->ij", normal, ray)) / (
            np.linalg.norm(normal, axis=-1) * np.linalg.norm(ray, axis=-1)
        )
    out[1:-1, 1:-1] = np.clip(cos, 0.0, 1.0)  # NaN stays NaN (a neighbour unmeasured, or a degenerate normal)
    return out
