"""Samples along rays inside the voxels each ray crosses (the core's ``VoxelMap.sample_rays``).

Rays come from :func:`o2vmap.geometry.pixel_rays` / :func:`o2vmap.geometry.camera_rays` (``t`` = z-depth).
The plain reference of the sampler, :func:`o2vmap.reference.field.sample_rays_reference`, serves the tests only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt


def sample_rays(
    voxel_map: Any,
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    t_max: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float32] | None,
    n_stratified: int,
    n_surface: int,
    surface_band: float = 0.05,
    seed: int = 0,
    jitter: bool = True,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Samples along rays: stratified over crossed allocated voxels plus near the given depth.

    Args:
        voxel_map: The core map (``o2vmap._core.VoxelMap``).
        origins: ``(R, 3)`` ray origins.
        directions: ``(R, 3)`` ray directions (not necessarily unit; t is in units of their length).
        t_max: ``(R,)`` end of each ray.
        depth: ``(R,)`` depth guiding the near-surface samples (0 or NaN = none), or None.
        n_stratified: k, stratified samples per ray over the union of crossed voxel intervals.
        n_surface: j, samples per ray in ``[(1 - band) d, (1 + band) d]``.
        surface_band: Relative half width of the near-surface band.
        seed: Seed of the jitter.
        jitter: Random offsets inside strata (False: strata midpoints).

    Returns:
        ``(t (R, k + j) float32, valid (R, k + j) bool)``, valid samples first and ascending, invalid ones at
        the end of their row with ``t = t_max``.
    """
    origins = np.ascontiguousarray(origins, dtype=np.float32)
    directions = np.ascontiguousarray(directions, dtype=np.float32)
    t_max = np.ascontiguousarray(t_max, dtype=np.float32).reshape(-1)
    if depth is None:
        depth = np.zeros(origins.shape[0], dtype=np.float32)
    depth = np.ascontiguousarray(depth, dtype=np.float32).reshape(-1)
    return voxel_map.sample_rays(
        origins,
        directions,
        t_max,
        depth,
        int(n_stratified),
        int(n_surface),
        surface_band=float(surface_band),
        seed=int(seed),
        jitter=bool(jitter),
    )
