"""Plain reference of the perception schedule's novelty (:mod:`o2vmap.semantic.schedule`), for tests.

A second formulation of the same rule: incidence cosines from ``np.gradient`` of the strided camera-frame points
(instead of explicit central differences), per-voxel records from a sort over all observations (instead of
unbuffered ``ufunc.at`` updates and ``searchsorted`` lookups), dense id tables, and the seen-well test written out per record.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def incidence_cosines(depth: np.ndarray, K: np.ndarray, stride: int, depth_min: float, depth_max: float) -> np.ndarray:
    """``|cos|`` between the viewing ray and the surface normal on the stride grid; NaN where unknown.

    Args:
        depth: ``(H, W)`` meters.
        K: ``(3, 3)`` intrinsics.
        stride: Grid step.
        depth_min: Nearest measured depth.
        depth_max: Farthest measured depth.

    Returns:
        ``(ceil(H / stride), ceil(W / stride))`` float64.
    """
    z = depth[::stride, ::stride].astype(np.float64)
    z = np.where(np.isfinite(z) & (z > 0) & (z >= depth_min) & (z <= depth_max), z, np.nan)
    rows, cols = z.shape
    vv, uu = np.meshgrid(np.arange(rows) * stride, np.arange(cols) * stride, indexing="ij")
    x = (uu - K[0, 2]) / K[0, 0] * z
    y = (vv - K[1, 2]) / K[1, 1] * z
    out = np.full((rows, cols), np.nan)
    if rows < 3 or cols < 3:
        return out
    # np.gradient's interior values are central differences / 2: the normal's direction is the same
    grads = [np.gradient(c) for c in (x, y, z)]  # each: (d/drow, d/dcol)
    t_col = np.stack([g[1] for g in grads], axis=-1)
    t_row = np.stack([g[0] for g in grads], axis=-1)
    n = np.cross(t_col, t_row)
    p = np.stack([x, y, z], axis=-1)
    cos = np.abs((n * p).sum(-1)) / (np.linalg.norm(n, axis=-1) * np.linalg.norm(p, axis=-1))
    out[1:-1, 1:-1] = cos[1:-1, 1:-1]
    return out


def voxel_record(
    observations: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per voxel id: nearest distance and best cosine over observations ``(ids, distance, cosine)``.

    NaN cosines count as 0 and ids < 0 are dropped, as the fast record does.

    Returns:
        ``(ids ascending, distance, cosine)``.
    """
    if not observations:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    ids = np.concatenate([np.asarray(o[0], np.int64) for o in observations])
    dist = np.concatenate([np.asarray(o[1], np.float64) for o in observations])
    cos = np.nan_to_num(np.concatenate([np.asarray(o[2], np.float64) for o in observations]), nan=0.0)
    keep = ids >= 0
    ids, dist, cos = ids[keep], dist[keep], cos[keep]
    uniq = np.unique(ids)
    by_dist = np.lexsort((dist, ids))  # within each id, nearest first
    by_cos = np.lexsort((-cos, ids))  # within each id, best cosine first
    first = np.r_[True, ids[by_dist][1:] != ids[by_dist][:-1]]
    return uniq, dist[by_dist][first], cos[by_cos][np.r_[True, ids[by_cos][1:] != ids[by_cos][:-1]]]


def novelty(
    ids: np.ndarray,
    distance: np.ndarray,
    cosine: np.ndarray,
    cells: int,
    records: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    distance_ratio: float,
    max_angle_deg: float,
) -> float | None:
    """Share of ``cells`` whose point is new to every record (see :func:`o2vmap.semantic.schedule.novelty`)."""
    if len(ids) == 0 or cells == 0:
        return None
    c_min = math.cos(math.radians(max_angle_deg))
    ids = np.asarray(ids, np.int64)
    old = np.zeros(len(ids), bool)
    top = int(max(ids.max(initial=-1), *(int(r[0].max(initial=-1)) for r in records), -1)) + 2
    for rec_ids, rec_dist, rec_cos in records:
        table_d = np.full(top, math.inf)  # dense tables over all ids; the last entry stands for id -1
        table_c = np.zeros(top)
        table_d[rec_ids] = rec_dist
        table_c[rec_ids] = rec_cos
        d, c = table_d[ids], table_c[ids]  # ids -1 read the last entry: never seen
        close = d <= distance_ratio * np.asarray(distance, np.float64)
        with np.errstate(invalid="ignore"):
            better_angle = (c < c_min) & (np.asarray(cosine, np.float64) >= c_min)
        old |= close & ~better_angle
    return float(np.count_nonzero((ids < 0) | ~old)) / float(cells)
