"""Depth-to-color registration: a depth image of one camera as the color camera would measure it.

Each depth pixel ``(u, v)`` with depth ``z`` is a point ``z K_d^-1 (u, v, 1)`` of the depth camera; the rigid
transform ``T_color_depth`` moves it into the color camera, whose ``K_c`` projects it. A depth pixel covers a small
square; its four corners, projected at the same depth, bound the color pixels it lands on (librealsense's
``align`` projects two of them), so a depth camera of lower resolution than the color camera leaves no one-pixel holes. Where several
points land on one color pixel the nearest wins (a z-buffer), so a foreground edge hides what is behind it. The
result is the depth along the color camera's optical axis, in metres, 0 where no point landed.

Vectorised over pixels (a loop only over the at most ``MAX_FOOTPRINT**2`` pixel offsets of a footprint).
"""

from __future__ import annotations

import numpy as np

from o2vmap.geometry import Intrinsics, backproject_depth, check_pose

MAX_FOOTPRINT = 4
"""Largest footprint side (color pixels) of one depth pixel; a larger scale ratio leaves gaps instead."""


def _project(points: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``(x, y)`` and depth ``z`` of camera-frame points ``(N, 3)``."""
    z = points[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    return k.fx * points[:, 0] / safe + k.cx, k.fy * points[:, 1] / safe + k.cy, z


def register_depth(
    depth: np.ndarray, depth_intrinsics: Intrinsics, color_intrinsics: Intrinsics, color_from_depth: np.ndarray
) -> np.ndarray:
    """Register a depth image to the color camera.

    Args:
        depth: float32 ``(H_d, W_d)`` metres of the depth camera, 0 = none.
        depth_intrinsics: The depth camera (its size is ``depth``'s).
        color_intrinsics: The color camera (the size and geometry of the result).
        color_from_depth: ``(4, 4)`` rigid ``T_color_depth``: depth-camera points into the color camera.

    Returns:
        float32 ``(H_c, W_c)`` metres along the color camera's axis, 0 where no depth landed.

    Raises:
        ValueError: ``depth`` does not match ``depth_intrinsics``, or ``color_from_depth`` is not a rigid transform.

    Example:
        >>> k = Intrinsics(4, 3, 2.0, 2.0, 1.5, 1.0)
        >>> d = np.full((3, 4), 1.5, np.float32)
        >>> bool(np.allclose(register_depth(d, k, k, np.eye(4)), d))
        True
    """
    d = np.asarray(depth)
    if d.shape != (depth_intrinsics.height, depth_intrinsics.width):
        raise ValueError(
            f"depth: expected shape ({depth_intrinsics.height}, {depth_intrinsics.width}) for the depth intrinsics,"
            f" got {d.shape}"
        )
    m = check_pose(color_from_depth, "color_from_depth")
    out = np.zeros((color_intrinsics.height, color_intrinsics.width), np.float32)
    # each measured pixel's centre in the color camera (the one back-projection: o2vmap.geometry)
    centres, pixels = backproject_depth(d.astype(np.float32, copy=False), depth_intrinsics.matrix(), m)
    if pixels.size == 0:
        return out
    kd = depth_intrinsics
    z = d.reshape(-1)[pixels].astype(np.float64)
    centre = centres.astype(np.float64)
    # a pixel step at depth z, along the depth camera's x and y axes, seen in the color camera
    step_u = (z / kd.fx)[:, None] * m[:3, 0][None, :]
    step_v = (z / kd.fy)[:, None] * m[:3, 1][None, :]
    corners = [_project(centre + du * step_u + dv * step_v, color_intrinsics) for du, dv in _CORNERS]
    ccx, ccy, zc = _project(centre, color_intrinsics)
    ok = (zc > 1e-6) & np.all([c[2] > 1e-6 for c in corners], axis=0)
    # color pixels whose centre lies inside the bounding box of the projected corners; at least the pixel under
    # the centre
    j0 = np.ceil(np.min([c[0] for c in corners], axis=0))
    j1 = np.floor(np.max([c[0] for c in corners], axis=0))
    i0 = np.ceil(np.min([c[1] for c in corners], axis=0))
    i1 = np.floor(np.max([c[1] for c in corners], axis=0))
    empty_x, empty_y = j1 < j0, i1 < i0
    j0 = np.where(empty_x, np.rint(ccx), j0)
    j1 = np.where(empty_x, np.rint(ccx), j1)
    i0 = np.where(empty_y, np.rint(ccy), i0)
    i1 = np.where(empty_y, np.rint(ccy), i1)
    width = np.clip(j1 - j0 + 1, 1, MAX_FOOTPRINT)
    height = np.clip(i1 - i0 + 1, 1, MAX_FOOTPRINT)
    flat_parts, z_parts = [], []
    wc, hc = color_intrinsics.width, color_intrinsics.height
    for di in range(MAX_FOOTPRINT):
        for dj in range(MAX_FOOTPRINT):
            take = ok & (di < height) & (dj < width)
            jj = j0[take] + dj
            ii = i0[take] + di
            inside = (jj >= 0) & (jj < wc) & (ii >= 0) & (ii < hc)
            flat_parts.append((ii[inside] * wc + jj[inside]).astype(np.int64))
            z_parts.append(zc[take][inside])
    flat = np.concatenate(flat_parts)
    zs = np.concatenate(z_parts)
    if flat.size == 0:
        return out
    order = np.lexsort((zs, flat))  # by pixel, nearest first
    flat, zs = flat[order], zs[order]
    first = np.r_[True, flat[1:] != flat[:-1]]
    out.reshape(-1)[flat[first]] = zs[first].astype(np.float32)
    return out


_CORNERS = ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5))
