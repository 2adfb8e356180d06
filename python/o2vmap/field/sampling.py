"""Rays from pixels and poses, and samples along them inside the voxels each ray crosses.

Camera rays use ``d_cam = K^-1 [u, v, 1]`` (z = 1 in the camera frame), so the ray parameter ``t`` equals the
z-depth and measured depth plugs in directly. Pixel ``(u, v)`` is the pixel whose center is at ``(u, v)``
(OpenCV).
Sampling calls the core's ``VoxelMap.sample_rays`` when the extension has it, otherwise the plain reference
:func:`o2vmap.reference.field.sample_rays_reference` (same contract, slower).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from o2vmap.reference.field import sample_rays_reference


def check_pose(pose: object, name: str = "pose") -> npt.NDArray[np.float64]:
    """Validate a 4x4 camera-to-world matrix (finite, rigid bottom row).

    Args:
        pose: The matrix (array-like).
        name: Argument name for error messages.

    Returns:
        The pose as ``(4, 4) float64``.
    """
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{name}: bottom row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    return arr


def check_intrinsics(K: object, name: str = "K") -> npt.NDArray[np.float64]:
    """Validate a 3x3 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with positive focal lengths.

    Args:
        K: The matrix (array-like).
        name: Argument name for error messages.

    Returns:
        ``K`` as ``(3, 3) float64``.
    """
    arr = np.asarray(K, dtype=np.float64)
    if arr.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {arr.shape}")
    if not np.isfinite(arr).all() or arr[0, 0] <= 0 or arr[1, 1] <= 0:
        raise ValueError(f"{name}: expected finite values and positive fx, fy, got {arr.tolist()}")
    return arr


def pixel_rays(
    pose: npt.ArrayLike, K: npt.ArrayLike, u: npt.ArrayLike, v: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """World rays through pixels ``(u, v)``.

    Args:
        pose: ``(4, 4)`` camera-to-world (OpenCV camera: x right, y down, z forward).
        K: ``(3, 3)`` intrinsics.
        u: ``(R,)`` pixel columns (float or int).
        v: ``(R,)`` pixel rows.

    Returns:
        ``(origins (R, 3) float32, directions (R, 3) float32)`` with ``t`` = z-depth along each direction.
    """
    return camera_rays(check_pose(pose), check_intrinsics(K), u, v)


def camera_rays(
    T: npt.NDArray[np.float64], Km: npt.NDArray[np.float64], u: npt.ArrayLike, v: npt.ArrayLike
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """:func:`pixel_rays` for a pose and intrinsics that are already validated.

    ``T`` and ``Km`` come from :func:`check_pose` and :func:`check_intrinsics` (the trainer's stored keyframes:
    no re-check on every batch).

    Args:
        T: ``(4, 4) float64`` camera-to-world.
        Km: ``(3, 3) float64`` intrinsics.
        u: ``(R,)`` pixel columns.
        v: ``(R,)`` pixel rows.

    Returns:
        ``(origins (R, 3) float32, directions (R, 3) float32)``.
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


def sample_rays(
    voxel_map: object,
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
        voxel_map: The core map.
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
    r = origins.shape[0]
    if depth is None:
        depth = np.zeros(r, dtype=np.float32)
    depth = np.ascontiguousarray(depth, dtype=np.float32).reshape(-1)
    core = getattr(voxel_map, "sample_rays", None)
    if core is not None:
        return core(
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
    return sample_rays_reference(
        voxel_map, origins, directions, t_max, depth, n_stratified, n_surface, surface_band, seed, jitter
    )
