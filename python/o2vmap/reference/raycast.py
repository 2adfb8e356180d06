"""Plain numpy references of ``VoxelMap.raycast`` (ray-voxel traversal) and ``VoxelMap.sample_rays``.

Every entry / exit parameter uses the float32 formula of the Rust core, ``(k * voxel_size - o) * (1 / d)``
for grid plane ``k``, so the references reproduce the core's results bit for bit:

- :func:`raycast_bruteforce` slab-tests every ray against every allocated voxel box (clear,
  ``O(rays x voxels)``; for small cases and as the ground truth);
- :func:`raycast_dda` walks the grid like the core (3D-DDA vectorised over rays, a loop over steps; voxel
  lookup by ``searchsorted`` over sorted key codes), fast enough for benchmarks;
- :func:`sample_rays` draws the stratified and surface samples from a traversal result with the core's
  counter-based generator (:func:`uniform01`).

Conventions (see ``crates/o2v_core/src/raycast.rs``): a ray is ``o + t d`` for ``t`` in ``[0, t_max]``; a
voxel is crossed when that set has positive length inside its box; a zero direction component (or one whose
reciprocal overflows) makes the ray parallel to the axis, inside cell ``k`` when ``k s <= o < (k + 1) s``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F32 = np.float32
MAX_STEPS_PER_RAY = 1 << 16
"""Most grid cells the core visits per ray (longer rays are cut there)."""

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)


def splitmix64(x: npt.ArrayLike) -> npt.NDArray[np.uint64]:
    """Splitmix64 mixer on uint64 arrays (wrapping arithmetic), as ``o2v_core::raycast::splitmix64``."""
    z = np.asarray(x, dtype=np.uint64) + _M1
    z = (z ^ (z >> np.uint64(30))) * _M2
    z = (z ^ (z >> np.uint64(27))) * _M3
    return z ^ (z >> np.uint64(31))


def uniform01(seed: int, ray: npt.ArrayLike, slot: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The core's counter-based uniform in ``[0, 1)`` (24 bits) of sample ``slot`` on ray ``ray``.

    Args:
        seed: The generator seed (0 <= seed < 2**64).
        ray: Ray indices (broadcast against ``slot``).
        slot: Sample slots: stratified bin ``b`` is slot ``b``, surface bin ``b`` is slot
            ``n_stratified + b``.

    Returns:
        float64 values, exactly the float32 values of the core.
    """
    key = splitmix64(np.uint64(seed) + splitmix64(ray))
    v = splitmix64(key + np.asarray(slot, dtype=np.uint64))
    return (v >> np.uint64(40)).astype(np.float64) * 2.0**-24


def _axis_terms(directions: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Per ray and axis: ``1 / d`` (0 where parallel) and the parallel mask."""
    with np.errstate(divide="ignore", over="ignore"):
        inv = F32(1.0) / directions
    parallel = (directions == 0) | ~np.isfinite(inv)
    return np.where(parallel, F32(0.0), inv).astype(F32), parallel


def _csr(
    ray: npt.NDArray[np.int64], order_key: npt.NDArray, n_rays: int, *values: npt.NDArray
) -> tuple[npt.NDArray[np.int64], ...]:
    """Sort hits by (ray, order_key) and build CSR offsets."""
    order = np.lexsort((order_key, ray))
    counts = np.bincount(ray, minlength=n_rays)
    offsets = np.zeros(n_rays + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return (offsets, *(v[order] for v in values))


def raycast_bruteforce(
    keys: npt.NDArray[np.int32],
    voxel_size: float,
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    t_max: npt.NDArray[np.float32],
    chunk_pairs: int = 1 << 22,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Crossed voxels of every ray by a slab test against every allocated voxel box.

    Args:
        keys: (B, 3) integer keys of the allocated base voxels, indexed by base voxel id.
        voxel_size: Side of a base voxel.
        origins: (R, 3) float32 ray origins.
        directions: (R, 3) float32 non-zero directions.
        t_max: (R,) float32 ray ends.
        chunk_pairs: Ray-voxel pairs evaluated at once (memory bound).

    Returns:
        ``(offsets (R+1,) int64, voxel_ids (V,) int64, t_near (V,) float32, t_far (V,) float32)``, hits of
        each ray ordered by ``t_near``.
    """
    keys = np.asarray(keys, dtype=np.int64)
    s = F32(voxel_size)
    lo_plane = keys.astype(F32) * s  # (B, 3)
    hi_plane = (keys + 1).astype(F32) * s
    inv, parallel = _axis_terms(directions)
    r, b = len(origins), len(keys)
    rays_per_chunk = max(1, chunk_pairs // max(b, 1))
    found: list[tuple[npt.NDArray, ...]] = []
    for start in range(0, r if b else 0, rays_per_chunk):
        sl = slice(start, min(start + rays_per_chunk, r))
        o, iv, par, tm = origins[sl, None, :], inv[sl, None, :], parallel[sl, None, :], t_max[sl, None]
        a = (lo_plane[None] - o) * iv  # (r, B, 3)
        c = (hi_plane[None] - o) * iv
        inside = (lo_plane[None] <= o) & (o < hi_plane[None])
        lo = np.where(par, np.where(inside, -np.inf, np.inf).astype(F32), np.minimum(a, c))
        hi = np.where(par, np.where(inside, np.inf, -np.inf).astype(F32), np.maximum(a, c))
        near = np.maximum(lo.max(axis=2), F32(0.0))
        far = np.minimum(hi.min(axis=2), tm)
        ri, vi = np.nonzero(near < far)
        found.append((ri + start, vi, near[ri, vi], far[ri, vi]))
    if found:
        ray, vid, tn, tf = (np.concatenate(x) for x in zip(*found, strict=True))
    else:
        ray, vid, tn, tf = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, F32), np.zeros(0, F32))
    return _csr(ray.astype(np.int64), tn, r, vid.astype(np.int64), tn.astype(F32), tf.astype(F32))


def raycast_dda(
    keys: npt.NDArray[np.int32],
    voxel_size: float,
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    t_max: npt.NDArray[np.float32],
    max_steps: int = MAX_STEPS_PER_RAY,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.float32], int]:
    """Crossed voxels of every ray by 3D-DDA inside the bounding box of the allocated voxels (as the core).

    Args:
        keys: (B, 3) integer keys of the allocated base voxels, indexed by base voxel id.
        voxel_size: Side of a base voxel.
        origins: (R, 3) float32 ray origins.
        directions: (R, 3) float32 non-zero directions.
        t_max: (R,) float32 ray ends.
        max_steps: Most grid cells visited per ray.

    Returns:
        ``(offsets, voxel_ids, t_near, t_far, steps)`` as :func:`raycast_bruteforce`, plus the total number of
        grid cells visited (the core's ``RayHits::steps``).
    """
    r = len(origins)
    keys = np.asarray(keys, dtype=np.int64)
    empty = (np.zeros(r + 1, np.int64), np.zeros(0, np.int64), np.zeros(0, F32), np.zeros(0, F32), 0)
    if len(keys) == 0 or r == 0:
        return empty
    s = F32(voxel_size)
    kmin, kmax = keys.min(axis=0), keys.max(axis=0)
    ext = kmax - kmin + 1
    codes = ((keys[:, 0] - kmin[0]) * ext[1] + (keys[:, 1] - kmin[1])) * ext[2] + (keys[:, 2] - kmin[2])
    by_code = np.argsort(codes)
    sorted_codes = codes[by_code]
    inv, parallel = _axis_terms(directions)
    pos = directions > 0
    o = origins

    def t_at(k: npt.NDArray[np.int64], axis_o: npt.NDArray, axis_inv: npt.NDArray) -> npt.NDArray[np.float32]:
        return (k.astype(F32) * s - axis_o) * axis_inv

    def cell(k, o_, inv_, pos_, par_):
        a, b = t_at(k, o_, inv_), t_at(k + 1, o_, inv_)
        entry = np.where(par_, F32(-np.inf), np.where(pos_, a, b)).astype(F32)
        exit_ = np.where(par_, F32(np.inf), np.where(pos_, b, a)).astype(F32)
        return entry, exit_

    # clip to the bounding box
    t0 = np.zeros(r, F32)
    t1 = t_max.astype(F32).copy()
    ok = np.ones(r, bool)
    for i in range(3):
        lo_t = t_at(np.full(r, kmin[i]), o[:, i], inv[:, i])
        hi_t = t_at(np.full(r, kmax[i] + 1), o[:, i], inv[:, i])
        entry = np.where(pos[:, i], lo_t, hi_t)
        exit_ = np.where(pos[:, i], hi_t, lo_t)
        par = parallel[:, i]
        inside = (F32(kmin[i]) * s <= o[:, i]) & (o[:, i] < F32(kmax[i] + 1) * s)
        ok &= ~par | inside
        t0 = np.where(par, t0, np.maximum(t0, entry))
        t1 = np.where(par, t1, np.minimum(t1, exit_))
    ok &= t0 < t1
    idx = np.nonzero(ok)[0]
    o, d, inv, par, pos, t0, t1, tm = (x[idx] for x in (o, directions, inv, parallel, pos, t0, t1, t_max))
    # start cell per axis: entry(k) <= t0 < exit(k), or k s <= o < (k + 1) s for a parallel axis
    key = np.empty((len(idx), 3), np.int64)
    for i in range(3):
        guess = np.where(par[:, i], o[:, i], o[:, i] + t0 * d[:, i])
        k = np.clip(np.floor(guess / s).astype(np.int64), kmin[i], kmax[i])
        step = np.where(par[:, i], 0, np.where(pos[:, i], 1, -1))
        while True:
            en, ex = cell(k, o[:, i], inv[:, i], pos[:, i], par[:, i])
            lo_ok = k.astype(F32) * s <= o[:, i]
            hi_ok = o[:, i] < (k + 1).astype(F32) * s
            back = np.where(par[:, i], k - 1, k - step)
            fwd = np.where(par[:, i], k + 1, k + step)
            go_back = np.where(par[:, i], ~lo_ok, en > t0) & (back >= kmin[i]) & (back <= kmax[i])
            go_fwd = np.where(par[:, i], ~hi_ok, ex <= t0) & (fwd >= kmin[i]) & (fwd <= kmax[i]) & ~go_back
            if not (go_back.any() or go_fwd.any()):
                break
            k = np.where(go_back, back, np.where(go_fwd, fwd, k))
        key[:, i] = k
    entry = np.empty((len(idx), 3), F32)
    exit_ = np.empty((len(idx), 3), F32)
    for i in range(3):
        entry[:, i], exit_[:, i] = cell(key[:, i], o[:, i], inv[:, i], pos[:, i], par[:, i])
    dirs = np.where(par, 0, np.where(pos, 1, -1))
    active = np.arange(len(idx))
    out: list[tuple[npt.NDArray, ...]] = []
    steps = 0
    for step_no in range(max_steps):
        if len(active) == 0:
            break
        steps += len(active)
        kk, en, ex = key[active], entry[active], exit_[active]
        near = np.maximum(en.max(axis=1), F32(0.0))
        far = np.minimum(ex.min(axis=1), tm[active])
        code = ((kk[:, 0] - kmin[0]) * ext[1] + (kk[:, 1] - kmin[1])) * ext[2] + (kk[:, 2] - kmin[2])
        j = np.minimum(np.searchsorted(sorted_codes, code), len(sorted_codes) - 1)
        hit = (sorted_codes[j] == code) & (near < far)
        out.append((idx[active[hit]], np.full(hit.sum(), step_no), by_code[j[hit]], near[hit], far[hit]))
        # step the axis left first (ties: x, then y, then z) -- argmin returns the first minimum
        a = np.argmin(ex, axis=1)
        rows = np.arange(len(active))
        t_next = ex[rows, a]
        go = t_next < t1[active]
        nk = kk[rows, a] + dirs[active, a]
        go &= (nk >= kmin[a]) & (nk <= kmax[a])
        active, a, nk = active[go], a[go], nk[go]
        key[active, a] = nk
        oa, ia, pa = o[active, a], inv[active, a], pos[active, a]
        en_a, ex_a = cell(nk, oa, ia, pa, np.zeros(len(active), bool))
        entry[active, a], exit_[active, a] = en_a, ex_a
    if not out:
        return empty[:4] + (steps,)
    ray, order, vid, tn, tf = (np.concatenate(x) for x in zip(*out, strict=True))
    offsets, vid, tn, tf = _csr(ray.astype(np.int64), order, r, vid.astype(np.int64), tn.astype(F32), tf.astype(F32))
    return offsets, vid, tn, tf, steps


def sample_rays(
    offsets: npt.NDArray[np.int64],
    t_near: npt.NDArray[np.float32],
    t_far: npt.NDArray[np.float32],
    t_max: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float32],
    n_stratified: int,
    n_surface: int,
    surface_band: float = 0.05,
    seed: int = 0,
    jitter: bool = True,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Stratified samples over the crossed voxels plus surface samples around ``depth`` (as ``sample_rays``).

    Args:
        offsets: (R+1,) CSR offsets of a traversal (``raycast_*``).
        t_near: (V,) entry parameters of the crossed voxels.
        t_far: (V,) exit parameters.
        t_max: (R,) ray ends (the ``t`` of invalid samples).
        depth: (R,) depth per ray in ray-parameter units; not finite or ``<= 0`` means no surface samples.
        n_stratified: ``k``, one sample per bin of equal crossed length.
        n_surface: ``j``, one sample per bin of ``[(1 - band) d, (1 + band) d]``.
        surface_band: Relative half-width of the band (taken as float32, like the core).
        seed: Seed of :func:`uniform01`.
        jitter: Uniform jitter in each bin; otherwise bin centers.

    Returns:
        ``(t (R, k+j) float32, valid (R, k+j) bool)``: valid samples first and ascending, invalid ones at
        ``t_max``.
    """
    r = len(offsets) - 1
    k, j = int(n_stratified), int(n_surface)
    counts = np.diff(offsets)
    rays = np.arange(r)
    cols: list[npt.NDArray[np.float64]] = []
    if k > 0:
        width = max(int(counts.max(initial=0)), 1)
        ray_of = np.repeat(rays, counts)
        col = np.arange(len(t_near)) - offsets[ray_of]
        lens = np.zeros((r, width))
        lens[ray_of, col] = t_far.astype(np.float64) - t_near.astype(np.float64)
        prefix = np.cumsum(lens, axis=1)  # sequential per row, as the core
        total = prefix[rays, np.maximum(counts - 1, 0)]
        # prefixes a sample may step past: all but the last crossed voxel
        steppable = np.where(np.arange(width)[None] < (counts - 1)[:, None], prefix, np.inf)
        has = counts > 0
        for b in range(k):
            u = uniform01(seed, rays, b) if jitter else np.full(r, 0.5)
            x = (b + u) / k * total
            v = (steppable <= x[:, None]).sum(axis=1)
            before = np.where(v > 0, prefix[rays, np.maximum(v - 1, 0)], 0.0)
            g = np.where(has, offsets[:-1] + v, 0)
            a = t_near[g] if len(t_near) else np.zeros(r, F32)
            c = t_far[g] if len(t_far) else np.zeros(r, F32)
            t = np.clip((a.astype(np.float64) + (x - before)).astype(F32), a, c)
            cols.append(np.where(has, t, np.inf))
    if j > 0:
        band = np.float64(F32(surface_band))
        d = depth.astype(np.float64)
        has_d = np.isfinite(d) & (d > 0)
        lo, hi = (1.0 - band) * d, (1.0 + band) * d
        for b in range(j):
            u = uniform01(seed, rays, k + b) if jitter else np.full(r, 0.5)
            t = (lo + (b + u) / j * (hi - lo)).astype(F32)
            cols.append(np.where(has_d, t, np.inf))
    if not cols:
        return np.zeros((r, 0), F32), np.zeros((r, 0), bool)
    t = np.sort(np.stack(cols, axis=1).astype(F32), axis=1)
    valid = np.isfinite(t)
    t = np.where(valid, t, t_max.astype(F32)[:, None]).astype(F32)
    return t, valid
