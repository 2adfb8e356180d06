"""Back-projection of a depth image to world points."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from o2vmap.geometry.intrinsics import check_intrinsics
from o2vmap.geometry.pose import check_pose


def backproject_depth(
    depth: npt.NDArray[np.floating],
    K: npt.ArrayLike,
    pose: npt.ArrayLike,
    *,
    stride: int = 1,
    depth_min: float = 0.0,
    depth_max: float = math.inf,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """World points of the measured pixels of a depth image.

    Pixels are taken on a ``stride`` grid (``u % stride == 0`` and ``v % stride == 0``) in row-major order; a pixel
    is measured when its depth ``z`` is finite, > 0 and in ``[depth_min, depth_max]`` (0, negative and non-finite
    values mean no measurement). Pixel ``(u, v)`` has its center at integer coordinates (OpenCV), so it maps to
    ``pose @ [(u - cx) / fx * z, (v - cy) / fy * z, z, 1]`` (computed in float64).

    Args:
        depth: ``(H, W)`` float depth along the optical axis, meters.
        K: ``(3, 3)`` pinhole intrinsics of the image (checked with :func:`~o2vmap.geometry.check_intrinsics`
            against its size).
        pose: ``(4, 4)`` camera-to-world, OpenCV camera (checked with :func:`~o2vmap.geometry.check_pose`).
        stride: Keep every ``stride``-th pixel along each axis (>= 1).
        depth_min: Nearest depth kept, meters (>= 0).
        depth_max: Farthest depth kept, meters (> ``depth_min``; may be infinite).

    Returns:
        ``(points, pixels)``: float32 ``(N, 3)`` world points and int64 ``(N,)`` flat pixel indices
        ``v * W + u`` of the full image.

    Raises:
        TypeError: ``depth`` is not a float array.
        ValueError: ``depth`` is not a non-empty 2-D array, a bad ``stride`` or depth range, or intrinsics or a
            pose that fail their checks (named).

    Example:
        >>> depth = np.array([[0.0, 2.0], [np.nan, 1.0]], np.float32)
        >>> points, pixels = backproject_depth(depth, [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]], np.eye(4))
        >>> points.tolist(), pixels.tolist()
        ([[2.0, 0.0, 2.0], [1.0, 1.0, 1.0]], [1, 3])
    """
    stride, depth_min, depth_max = check_depth_grid_args(depth, stride, depth_min, depth_max)
    height, width = depth.shape
    k = check_intrinsics(K, width, height)
    T = check_pose(pose)
    s = stride
    grid = depth[::s, ::s]
    with np.errstate(invalid="ignore"):
        measured = np.isfinite(grid) & (grid > 0) & (grid >= depth_min) & (grid <= depth_max)
    v, u = np.nonzero(measured)
    z = grid[v, u].astype(np.float64)
    v, u = v * s, u * s
    x = (u - k[0, 2]) / k[0, 0] * z
    y = (v - k[1, 2]) / k[1, 1] * z
    world = np.stack([x, y, z], axis=1) @ T[:3, :3].T + T[:3, 3]
    pixels = v.astype(np.int64) * width + u
    return np.ascontiguousarray(world, dtype=np.float32), pixels


def check_depth_grid_args(
    depth: object, stride: object, depth_min: object, depth_max: object
) -> tuple[int, float, float]:
    """Check the arguments of a strided pass over a depth image; the one rule of every such function here.

    Args:
        depth: Must be a non-empty ``(H, W)`` float array of meters.
        stride: Must be an integer >= 1.
        depth_min: Nearest measured depth, meters (finite, >= 0).
        depth_max: Farthest measured depth (> ``depth_min``; may be infinite).

    Returns:
        ``(stride, depth_min, depth_max)`` as int, float, float.

    Raises:
        TypeError: ``depth`` is not a float array.
        ValueError: ``depth`` is not a non-empty 2-D array, a bad ``stride`` or depth range (each named).

    Example:
        >>> check_depth_grid_args(np.ones((2, 2), np.float32), 2, 0.1, np.inf)
        (2, 0.1, inf)
    """
    if not isinstance(depth, np.ndarray) or not np.issubdtype(depth.dtype, np.floating):
        got = f"{depth.dtype} array" if isinstance(depth, np.ndarray) else type(depth).__name__
        raise TypeError(f"depth: expected a float (H, W) array of meters, got {got}")
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"depth: expected a non-empty (H, W) array, got shape {depth.shape}")
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride!r}")
    low, high = float(depth_min), float(depth_max)  # type: ignore[arg-type]
    if not (math.isfinite(low) and low >= 0.0 and high > low):
        raise ValueError(f"depth_min, depth_max: expected 0 <= depth_min < depth_max, got {low}, {high}")
    return int(stride), low, high
