"""Mesh extraction: occupancy on a grid in allocated voxels, marching cubes, f_c colors (files: :mod:`o2vmap.io.mesh_ply`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from o2vmap.field.config import MeshConfig
from o2vmap.field.model import NeuralField


@dataclass
class Mesh:
    """A triangle mesh with per-vertex colors."""

    vertices: npt.NDArray[np.float32]
    """``(V, 3)`` world positions."""
    faces: npt.NDArray[np.int32]
    """``(F, 3)`` vertex indices."""
    colors: npt.NDArray[np.uint8]
    """``(V, 3)`` RGB."""


@torch.no_grad()
def extract_mesh(field: NeuralField, config: MeshConfig | None = None) -> Mesh:
    """Marching cubes of the occupancy at ``config.level`` over the allocated voxels.

    A grid of step ``voxel_size / subdivisions`` covers the allocated voxels' bounding box; the field is
    evaluated
    (in chunks) only at grid points inside allocated voxels, other points count as empty, and cubes are
    computed
    only where the grid point is inside an allocated voxel.

    Args:
        field: The neural field.
        config: Mesh settings (the field's when None).

    Returns:
        The mesh (empty arrays when nothing is allocated or no surface crosses the level).
    """
    from skimage.measure import marching_cubes

    cfg = config or field.config.mesh
    if cfg.subdivisions < 1:
        raise ValueError(f"config.subdivisions: expected >= 1, got {cfg.subdivisions}")
    vmap = field.voxel_map
    empty = Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8))
    keys, _, _ = vmap.base_voxels()
    if keys.shape[0] == 0:
        return empty
    size = float(vmap.voxel_size)
    step = size / cfg.subdivisions
    lo = keys.min(axis=0).astype(np.float64) * size - step
    hi = (keys.max(axis=0).astype(np.float64) + 1) * size + step
    shape = tuple(int(x) for x in np.ceil((hi - lo) / step).astype(np.int64) + 1)
    n = int(np.prod(shape))
    occ = np.zeros(n, np.float32)
    inside = np.zeros(n, bool)
    chunk = max(1, int(cfg.chunk_points))
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        ijk = np.stack(np.unravel_index(np.arange(s, e), shape), axis=1)
        pts = (lo + ijk * step).astype(np.float32)
        sel = vmap.base_of_points(pts) >= 0
        inside[s:e] = sel
        if sel.any():
            o, _ = field(torch.from_numpy(pts[sel]), need_color=False)
            occ[s:e][sel] = o.cpu().numpy()
    occ = occ.reshape(shape)
    inside = inside.reshape(shape)
    if not inside.any() or occ.max() <= cfg.level or occ[inside].min() >= cfg.level:
        return empty
    verts, faces, _, _ = marching_cubes(occ, level=cfg.level, spacing=(step, step, step), mask=inside)
    verts = (verts + lo).astype(np.float32)
    colors = np.zeros((verts.shape[0], 3), np.float32)
    for s in range(0, verts.shape[0], chunk):
        _, c = field(torch.from_numpy(verts[s : s + chunk]))
        colors[s : s + chunk] = c.cpu().numpy()
    return Mesh(verts, faces.astype(np.int32), np.clip(np.round(colors * 255), 0, 255).astype(np.uint8))
