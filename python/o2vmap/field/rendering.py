"""Volume rendering with occupancies: ray weights, depth and color, and chunked rendering of whole images."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from o2vmap.field.config import FieldConfig
from o2vmap.field.model import NeuralField
from o2vmap.field.sampling import sample_rays
from o2vmap.field.tables import TableRows
from o2vmap.geometry import check_intrinsics, pixel_rays

_MIN_FREE = 1e-30
"""Smallest ``1 - o`` factor of the transmittance product (keeps the cumprod backward on its fast path)."""


def ray_weights(occupancy: torch.Tensor) -> torch.Tensor:
    """Weights ``w_i = o_i * prod_{j<i} (1 - o_j)`` along each row (samples sorted by t).

    Args:
        occupancy: ``(R, S)`` occupancies in [0, 1] (0 for invalid samples).

    Returns:
        ``(R, S)`` weights; each row sums to ``1 - prod_i (1 - o_i)`` <= 1. A fully occupied sample
        (``o = 1``) leaves a transmittance of at most :data:`_MIN_FREE` (1e-30) instead of exactly 0 behind it.
    """
    if occupancy.ndim != 2:
        raise ValueError(f"occupancy: expected shape (R, S), got {tuple(occupancy.shape)}")
    # clamped away from 0: torch's cumprod backward takes a slow per-row path (~8x slower) when any factor is
    # exactly 0, which saturated occupancies (sigmoid = 1.0 in float32) produce on trained surfaces
    free = torch.cumprod((1.0 - occupancy).clamp_min(_MIN_FREE), dim=1)
    transmittance = torch.cat([torch.ones_like(free[:, :1]), free[:, :-1]], dim=1)
    return occupancy * transmittance


@dataclass
class RayRender:
    """Rendered rays (torch, on the field's device)."""

    depth: torch.Tensor
    """``(R,)`` D = sum_i w_i t_i (z-depth for camera rays with z = 1 directions)."""
    color: torch.Tensor
    """``(R, 3)`` I = sum_i w_i c_i."""
    accumulation: torch.Tensor
    """``(R,)`` sum_i w_i."""
    weights: torch.Tensor
    """``(R, S)`` the weights w_i."""
    t: torch.Tensor
    """``(R, S)`` sample positions along the rays."""
    rows: TableRows | None = None
    """The gathered table rows (``render_samples(..., track_rows=True)``), else None."""
    grid_rows: TableRows | None = None
    """The gathered color hash grid rows (``render_samples(..., track_grid=True)`` with a grid), else None."""


def render_samples(
    field: NeuralField,
    origins: torch.Tensor,
    directions: torch.Tensor,
    t: torch.Tensor,
    valid: torch.Tensor,
    need_color: bool = True,
    color_min_weight: float = 0.0,
    track_rows: bool = False,
    track_grid: bool = False,
) -> RayRender:
    """Render rays from given samples, one batched field pass over all valid samples.

    Args:
        field: The neural field.
        origins: ``(R, 3)`` ray origins.
        directions: ``(R, 3)`` directions (t in their units).
        t: ``(R, S)`` samples, ascending among valid ones.
        valid: ``(R, S)`` which samples count (others get occupancy 0).
        need_color: Whether to run the color decoder.
        color_min_weight: Decode color only at samples whose (detached) weight exceeds this; the others count
            as color 0 (their share of I is below ``color_min_weight`` each). 0 = every valid sample.
        track_rows: Differentiate through a gathered copy of the touched table rows (``RayRender.rows``)
            instead of the tables (see :meth:`NeuralField.encode`).
        track_grid: The same for the color hash grid rows (``RayRender.grid_rows``).

    Returns:
        The rendered depth, color, accumulation and weights.
    """
    dev = field.device
    origins = origins.to(dev, torch.float32)
    directions = directions.to(dev, torch.float32)
    t = t.to(dev, torch.float32)
    valid = valid.to(dev, torch.bool)
    r, s = t.shape
    if origins.shape != (r, 3) or directions.shape != (r, 3) or valid.shape != (r, s):
        raise ValueError(
            f"origins/directions/valid: expected (R, 3), (R, 3), (R, S) for t of shape {(r, s)}, got "
            f"{tuple(origins.shape)}, {tuple(directions.shape)}, {tuple(valid.shape)}"
        )
    idx = torch.nonzero(valid.reshape(-1), as_tuple=True)[0]
    pts = (origins[:, None, :] + t[..., None] * directions[:, None, :]).reshape(-1, 3).index_select(0, idx)
    enc = field.encode(pts, track_rows=track_rows, track_grid=track_grid)
    occ_v = field.decode_occupancy(enc)
    occ = t.new_zeros(r * s).index_copy(0, idx, occ_v).reshape(r, s)
    w = ray_weights(occ)
    col_v = t.new_zeros(idx.numel(), 3)
    if need_color:
        subset = None
        if color_min_weight > 0:
            subset = w.detach().reshape(-1).index_select(0, idx).index_select(0, enc.index) > color_min_weight
        col_v = field.decode_color(enc, subset)
    col = t.new_zeros(r * s, 3).index_copy(0, idx, col_v).reshape(r, s, 3)
    return RayRender(
        depth=(w * t).sum(dim=1),
        color=(w[..., None] * col).sum(dim=1),
        accumulation=w.sum(dim=1),
        weights=w,
        t=t,
        rows=enc.rows,
        grid_rows=enc.grid_rows,
    )


@dataclass
class ImageRender:
    """A rendered view (numpy, on the CPU)."""

    depth: npt.NDArray[np.float32]
    """``(H, W)`` z-depth in meters (D / A where normalised, see ``RenderConfig.normalize``)."""
    color: npt.NDArray[np.float32]
    """``(H, W, 3)`` RGB in [0, 1] (I / A where normalised)."""
    accumulation: npt.NDArray[np.float32]
    """``(H, W)`` accumulated weight (0: the ray met nothing)."""
    sample_points: npt.NDArray[np.float32]
    """``(H, W, n, 3)`` world points of the n highest-weight samples of each pixel (sorted by t)."""
    sample_t: npt.NDArray[np.float32]
    """``(H, W, n)`` their t (z-depth)."""
    sample_weights: npt.NDArray[np.float32]
    """``(H, W, n)`` their weights (0 where a pixel has fewer samples)."""


@torch.no_grad()
def render_rays(
    field: NeuralField,
    origins: npt.NDArray[np.float32],
    directions: npt.NDArray[np.float32],
    config: FieldConfig | None = None,
    seed: int = 0,
) -> RayRender:
    """Render rays with no measured depth: coarse stratified pass, then a pass around the coarse depth.

    Args:
        field: The neural field.
        origins: ``(R, 3)`` origins.
        directions: ``(R, 3)`` directions with z = 1 in the camera frame (t = z-depth).
        config: Settings (the field's when None).
        seed: Seed of the sample jitter.

    Returns:
        The merged two-pass render of the rays (samples of both passes, sorted).
    """
    cfg = config or field.config
    rc, sc = cfg.render, cfg.sampling
    r = origins.shape[0]
    t_max = np.full(r, sc.far, np.float32)
    t, valid = sample_rays(field.voxel_map, origins, directions, t_max, None, rc.n_coarse, 0, seed=seed)
    o_t = torch.from_numpy(origins)
    d_t = torch.from_numpy(directions)
    out = render_samples(field, o_t, d_t, torch.from_numpy(t), torch.from_numpy(valid), need_color=not rc.two_pass)
    if not rc.two_pass:
        return out
    # coarse depth: the weight median (robust to a faint floater in front, unlike the weighted mean)
    cdf = torch.cumsum(out.weights, dim=1)
    first = torch.argmax((cdf >= 0.5 * out.accumulation[:, None]).to(torch.uint8), dim=1)
    coarse = torch.gather(out.t, 1, first[:, None])[:, 0]
    hit = (out.accumulation > 0.5).cpu().numpy()
    coarse = np.where(hit, coarse.cpu().numpy(), 0.0).astype(np.float32)
    # final pass: the training distribution (stratified + near-surface) around the coarse depth, so
    # occupancies
    # are integrated as they were fitted
    t_end = np.where(hit, coarse + sc.truncation, sc.far).astype(np.float32)
    t_all, v_all = sample_rays(
        field.voxel_map,
        origins,
        directions,
        t_end,
        coarse,
        sc.n_stratified,
        sc.n_surface,
        sc.surface_band,
        seed=seed + 1,
    )
    return render_samples(
        field,
        o_t,
        d_t,
        torch.from_numpy(t_all),
        torch.from_numpy(v_all),
        color_min_weight=sc.color_min_weight,
    )


@torch.no_grad()
def render(
    field: NeuralField,
    pose: npt.ArrayLike,
    K: npt.ArrayLike,
    width: int,
    height: int,
    config: FieldConfig | None = None,
    background: npt.ArrayLike | None = None,
) -> ImageRender:
    """Render depth, color, accumulation and near-surface samples of a pinhole view, in bounded-memory chunks.

    Args:
        field: The neural field.
        pose: ``(4, 4)`` camera-to-world (OpenCV).
        K: ``(3, 3)`` intrinsics of a ``width x height`` image (scale them to render at another size).
        width: Image width in pixels.
        height: Image height in pixels.
        config: Settings (the field's when None).
        background: RGB in [0, 1] behind the field: pixels that keep the raw sums (accumulated weight A at or
            below ``render.min_accumulation``, or every pixel without ``render.normalize``) get ``(1 - A)``
            of it added to their color. None: black.

    Returns:
        The rendered view.
    """
    cfg = config or field.config
    bg = None
    if background is not None:
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != (3,) or not np.all(np.isfinite(bg)):
            raise ValueError(f"background: expected 3 finite RGB values, got {bg.tolist()}")
        bg = torch.from_numpy(bg).to(field.device)
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width, height: expected positive sizes, got {width} x {height}")
    width, height = int(width), int(height)
    check_intrinsics(K, width, height)
    vv, uu = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    origins, dirs = pixel_rays(pose, K, uu.reshape(-1), vv.reshape(-1))
    n = width * height
    keep = cfg.render.keep_samples
    depth = np.zeros(n, np.float32)
    color = np.zeros((n, 3), np.float32)
    acc = np.zeros(n, np.float32)
    s_t = np.zeros((n, keep), np.float32)
    s_w = np.zeros((n, keep), np.float32)
    chunk = max(1, int(cfg.render.chunk_rays))
    for c, s in enumerate(range(0, n, chunk)):
        e = min(n, s + chunk)
        out = render_rays(field, origins[s:e], dirs[s:e], cfg, seed=cfg.seed + 7919 * c)
        d_c, c_c, a_c = out.depth, out.color, out.accumulation
        raw = torch.ones_like(a_c, dtype=torch.bool)
        if cfg.render.normalize:
            hit = a_c > cfg.render.min_accumulation
            raw = ~hit
            inv = torch.where(hit, 1.0 / a_c.clamp_min(1e-12), torch.ones_like(a_c))
            d_c, c_c = d_c * inv, c_c * inv[:, None]
        if bg is not None:
            c_c = c_c + torch.where(raw, (1.0 - a_c).clamp_min(0.0), torch.zeros_like(a_c))[:, None] * bg
        depth[s:e] = d_c.cpu().numpy()
        color[s:e] = c_c.cpu().numpy()
        acc[s:e] = a_c.cpu().numpy()
        k = min(keep, out.weights.shape[1])
        top = torch.topk(out.weights, k, dim=1).indices.sort(dim=1).values
        s_t[s:e, :k] = torch.gather(out.t, 1, top).cpu().numpy()
        s_w[s:e, :k] = torch.gather(out.weights, 1, top).cpu().numpy()
    pts = origins[:, None, :] + s_t[..., None] * dirs[:, None, :]
    return ImageRender(
        depth=depth.reshape(height, width),
        color=color.reshape(height, width, 3),
        accumulation=acc.reshape(height, width),
        sample_points=pts.reshape(height, width, keep, 3).astype(np.float32),
        sample_t=s_t.reshape(height, width, keep),
        sample_weights=s_w.reshape(height, width, keep),
    )
