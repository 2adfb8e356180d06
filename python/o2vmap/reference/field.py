"""Plain references for the field: ray sampling over allocated voxels and volume-rendering weights.

They define the contracts that the fast paths (the core's ``sample_rays``, the batched renderer) are tested
against.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch


def sample_rays_reference(
    voxel_map: object,
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    t_max: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float32],
    n_stratified: int,
    n_surface: int,
    surface_band: float = 0.05,
    seed: int = 0,
    jitter: bool = True,
    substeps: int = 4,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Reference of ``VoxelMap.sample_rays`` by dense marching (cells of voxel_size / substeps along rays).

    The occupied length of each ray (cells whose center lies in an allocated voxel, over ``[0, t_max]``) is
    cut into
    ``n_stratified`` equal strata, one sample in each (inverse CDF); ``n_surface`` stratified samples cover
    ``[(1 - band) d, (1 + band) d]`` where ``d`` is a positive finite depth and are valid inside allocated
    voxels.

    Returns:
        ``(t (R, k + j), valid (R, k + j))``: valid samples first, ascending; invalid ones hold ``t_max``.
    """
    rng = np.random.default_rng(seed)
    r = origins.shape[0]
    k, j = int(n_stratified), int(n_surface)
    if r == 0:
        return np.zeros((0, k + j), np.float32), np.zeros((0, k + j), bool)
    norm = np.linalg.norm(directions, axis=1).astype(np.float64)
    norm = np.where(norm > 0, norm, 1.0)
    step = voxel_map.voxel_size / substeps / norm  # (R,) cell length in t units
    t_max64 = t_max.astype(np.float64)
    n_cells = int(np.ceil(np.max(t_max64 / step))) if r else 0
    n_cells = max(n_cells, 1)
    ts, vs = [], []
    chunk = max(1, 2_000_000 // n_cells)
    for s in range(0, r, chunk):
        e = min(r, s + chunk)
        tc = (np.arange(n_cells)[None, :] + 0.5) * step[s:e, None]  # cell centers
        pts = origins[s:e, None, :] + tc[..., None] * directions[s:e, None, :]
        base = voxel_map.base_of_points(np.ascontiguousarray(pts.reshape(-1, 3), dtype=np.float32))
        occ = (base.reshape(e - s, n_cells) >= 0) & (tc + 0.5 * step[s:e, None] <= t_max64[s:e, None])
        length = occ * step[s:e, None]
        cum = np.cumsum(length, axis=1)
        total = cum[:, -1]
        off = rng.random((e - s, k)) if jitter else np.full((e - s, k), 0.5)
        u = (np.arange(k)[None, :] + off) / max(k, 1) * total[:, None]
        cum_t = torch.from_numpy(cum)
        idx = torch.searchsorted(cum_t, torch.from_numpy(u), right=True).numpy().clip(0, n_cells - 1)
        before = np.take_along_axis(cum - length, idx, axis=1)
        t_str = idx * step[s:e, None] + (u - before)
        v_str = np.broadcast_to(total[:, None] > 0, t_str.shape)
        d = depth[s:e].astype(np.float64)
        has_d = np.isfinite(d) & (d > 0)
        d0 = np.where(has_d, d, 0.0)
        off = rng.random((e - s, j)) if jitter else np.full((e - s, j), 0.5)
        t_srf = d0[:, None] * (1 - surface_band + 2 * surface_band * (np.arange(j)[None, :] + off) / max(j, 1))
        v_srf = np.broadcast_to(has_d[:, None], t_srf.shape)
        t_all = np.concatenate([t_str, t_srf], axis=1)
        v_all = np.concatenate([v_str, v_srf], axis=1)
        key = np.where(v_all, t_all, np.inf)
        order = np.argsort(key, axis=1, kind="stable")
        t_all = np.take_along_axis(t_all, order, axis=1)
        v_all = np.take_along_axis(v_all, order, axis=1)
        t_all = np.where(v_all, t_all, t_max64[s:e, None])
        ts.append(t_all.astype(np.float32))
        vs.append(v_all)
    return np.concatenate(ts), np.concatenate(vs)


def ray_weights_reference(occupancy: torch.Tensor) -> torch.Tensor:
    """``w_i = o_i * prod_{j<i} (1 - o_j)`` with explicit loops (rows = rays, samples sorted by t)."""
    out = torch.zeros_like(occupancy)
    for r in range(occupancy.shape[0]):
        trans = 1.0
        for i in range(occupancy.shape[1]):
            out[r, i] = occupancy[r, i] * trans
            trans = trans * (1.0 - occupancy[r, i])
    return out


def interpolate_reference(table: torch.Tensor, ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``out[p] = sum_k weights[p, k] * table[ids[p, k]]`` by plain gathering (autograd through indexing)."""
    return (table[ids] * weights[..., None].to(table.dtype)).sum(dim=1)
