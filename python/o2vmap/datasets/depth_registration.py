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

from o2vmap.datasets.intrinsics import Intrinsics

MAX_FOOTPRINT = 4
"""Largest footprint side (color pixels) of one depth pixel; a larger scale ratio leaves gaps instead."""


def _project(x: np.ndarray, y: np.ndarray, z: np.ndarray, m: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, ...]:
    px = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
    py = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
    pz = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
    safe = np.where(pz > 1e-6, pz, 1.0)
    return k.fx * px / safe + k.cx, k.fy * py / safe + k.cy, pz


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
        ValueError: ``depth`` does not match ``depth_intrinsics``, or ``color_from_depth`` is not a 4x4 finite matrix.

    Example:
        >>> k = Intrinsics(4, 3, 2.0, 2.0, 1.5, 1.0)
        >>> d = np.full((3, 4), 1.5, np.float32)
        >>> bool(np.allclose(register_depth(d, k, k, np.eye(4)), d))
        True
    """
    d = np.asarray(depth)
    if d.shape != (depth_intrinsics.height, depth_intrinsics.width):
        raise ValueError(
            f"depth: expected {depth_intrinsics.width}x{depth_intrinsics.height} for the depth intrinsics, got"
            f" {d.shape[1] if d.ndim == 2 else d.shape}x{d.shape[0] if d.ndim == 2 else ''}"
        )
    m = np.asarray(color_from_depth, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"color_from_depth: expected a finite 4x4 transform, got shape {m.shape}")
    out = np.zeros((color_intrinsics.height, color_intrinsics.width), np.float32)
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    if v.size == 0:
        return out
    z = d[v, u].astype(np.float64)
    kd = depth_intrinsics

    def corner(du: float, dv: float) -> tuple[np.ndarray, ...]:
        x = (u + du - kd.cx) / kd.fx * z
        y = (v + dv - kd.cy) / kd.fy * z
        return _project(x, y, z, m, color_intrinsics)

    corners = [corner(du, dv) for du, dv in ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5))]
    ccx, ccy, zc = corner(0.0, 0.0)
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
