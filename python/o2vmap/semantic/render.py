"""Rendered relevance of a view: per-pixel weighted surface samples, each sample's leaf relevancy, composited.

A view is described by :class:`RelevanceSamples` (``n`` world points per pixel with weights). Three sources:

- :func:`samples_from_field`: the neural field's rendered near-surface samples and their ray weights
  ``w_i = o_i prod_{j<i}(1 - o_j)`` (the paper's rendered fused feature, here composited after the relevancy);
- :func:`samples_from_depth`: one sample of weight 1 per pixel at the back-projected measured depth;
- :func:`samples_from_voxels`: one sample per pixel at the midpoint of the first allocated base voxel the ray
  crosses (no field, no depth).

:func:`composite_relevance` looks up each sample's leaf (``leaf_of_points``) and its relevancy and returns, per
pixel, ``sum_i w_i r_i / sum_i w_i`` over the samples whose leaf holds a language observation (0 where none).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.geometry import pixel_rays


@dataclass
class RelevanceSamples:
    """Per-pixel world samples of a view."""

    points: np.ndarray
    """float32 ``(H, W, n, 3)`` world points."""
    weights: np.ndarray
    """float32 ``(H, W, n)`` non-negative weights (0 for no sample)."""

    def __post_init__(self) -> None:
        """Check shapes (ValueError naming the field)."""
        self.points = np.asarray(self.points, dtype=np.float32)
        self.weights = np.asarray(self.weights, dtype=np.float32)
        if self.points.ndim != 4 or self.points.shape[-1] != 3:
            raise ValueError(f"points: expected (H, W, n, 3), got shape {self.points.shape}")
        if self.weights.shape != self.points.shape[:3]:
            raise ValueError(f"weights: expected shape {self.points.shape[:3]}, got {self.weights.shape}")

    @property
    def surface(self) -> np.ndarray:
        """float32 ``(H, W, 3)``: each pixel's highest-weight sample point (NaN where the pixel has none)."""
        best = self.weights.argmax(axis=2)
        pts = np.take_along_axis(self.points, best[..., None, None], axis=2)[:, :, 0]
        pts = pts.copy()
        pts[self.weights.max(axis=2) <= 0] = np.nan
        return pts


def samples_from_depth(depth: np.ndarray, pose: np.ndarray, K: np.ndarray) -> RelevanceSamples:
    """One sample per pixel at the measured depth (weight 1 where depth is finite and > 0)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got shape {depth.shape}")
    h, w = depth.shape
    vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    o, d = pixel_rays(pose, K, uu.reshape(-1), vv.reshape(-1))
    z = depth.reshape(-1)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z) & (z > 0)
    pts = o + d * np.where(ok, z, 0.0)[:, None]
    return RelevanceSamples(pts.reshape(h, w, 1, 3), ok.astype(np.float32).reshape(h, w, 1))


def samples_from_voxels(
    voxel_map: Any, pose: np.ndarray, K: np.ndarray, width: int, height: int, far: float = 12.0
) -> RelevanceSamples:
    """One sample per pixel at the midpoint of the first allocated base voxel along its ray (weight 1 if any)."""
    vv, uu = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    o, d = pixel_rays(pose, K, uu.reshape(-1), vv.reshape(-1))
    n = o.shape[0]
    pts = np.zeros((n, 3), np.float32)
    ok = np.zeros(n, bool)
    if voxel_map.num_base_voxels:
        offsets, _, t_near, t_far = voxel_map.raycast(o, d, np.full(n, far, np.float32))
        hit = offsets[1:] > offsets[:-1]
        first = offsets[:-1][hit]
        t = 0.5 * (t_near[first] + t_far[first])
        pts[hit] = o[hit] + d[hit] * t[:, None]
        ok = hit
    return RelevanceSamples(pts.reshape(height, width, 1, 3), ok.astype(np.float32).reshape(height, width, 1))


def samples_from_field(trainer: Any, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> RelevanceSamples:
    """The field's rendered highest-weight near-surface samples and their ray weights."""
    view = trainer.render(pose, K, int(width), int(height))
    return RelevanceSamples(view.sample_points, view.sample_weights)


def composite_relevance(
    voxel_map: Any,
    samples: RelevanceSamples,
    leaf_ids: np.ndarray,
    leaf_relevancy: np.ndarray,
    leaf_observed: np.ndarray,
) -> np.ndarray:
    """Per-pixel relevance: weight-normalised relevancy of the observed leaves the samples fall in.

    ``out[p] = sum_i w_i r(leaf(x_i)) / sum_i w_i`` over the samples ``i`` of pixel ``p`` with ``w_i > 0`` whose
    leaf is observed; 0 where a pixel has no such sample.

    Args:
        voxel_map: The core map (for ``leaf_of_points``).
        samples: The view's samples.
        leaf_ids: ``(L,)`` leaf node ids.
        leaf_relevancy: ``(L,)`` their relevancy.
        leaf_observed: ``(L,)`` whether each leaf holds a language observation.

    Returns:
        float32 ``(H, W)``.
    """
    h, w, n = samples.weights.shape
    leaf_ids = np.asarray(leaf_ids, dtype=np.int64)
    num_nodes = int(voxel_map.num_nodes)
    table = np.zeros(num_nodes + 1, np.float32)  # last row: "no leaf"
    observed = np.zeros(num_nodes + 1, bool)
    table[leaf_ids] = leaf_relevancy
    observed[leaf_ids] = leaf_observed
    flat_w = samples.weights.reshape(-1)
    use = np.flatnonzero(flat_w > 0)
    leaf = np.full(flat_w.shape[0], num_nodes, np.int64)
    if use.size:
        pts = np.ascontiguousarray(samples.points.reshape(-1, 3)[use])
        found = voxel_map.leaf_of_points(pts)
        leaf[use] = np.where(found >= 0, found, num_nodes)
    wt = np.where(observed[leaf], flat_w, 0.0).reshape(h, w, n)
    rel = table[leaf].reshape(h, w, n)
    den = wt.sum(axis=2)
    num = (wt * rel).sum(axis=2)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0).astype(np.float32)


def adaptive_threshold(leaf_relevancy: np.ndarray, leaf_observed: np.ndarray, floor: float, ratio: float) -> float:
    """The ``threshold`` rule's level: ``max(floor, median + ratio * (max - median))`` over the observed leaves.

    With no observed leaf the level is ``inf`` (nothing is segmented).
    """
    r = np.asarray(leaf_relevancy, dtype=np.float64)[np.asarray(leaf_observed, bool)]
    if r.size == 0:
        return float("inf")
    med, top = float(np.median(r)), float(r.max())
    return max(float(floor), med + float(ratio) * (top - med))


def segment_mask(
    relevance: np.ndarray,
    threshold: float,
    rule: str = "threshold",
    surface: np.ndarray | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Boolean mask of a view from its relevance image.

    Args:
        relevance: float32 ``(H, W)``.
        threshold: Level of the ``threshold`` rule (pixels with ``relevance >= threshold``).
        rule: ``threshold``, ``instance`` (pixels whose ``surface`` point lies in ``box``) or ``both``.
        surface: ``(H, W, 3)`` surface point per pixel (NaN: none); needed by ``instance`` and ``both``.
        box: ``(lo (3,), hi (3,))`` of the top instance (margin included); None: no instance, nothing inside.

    Returns:
        bool ``(H, W)``.
    """
    by_level = np.asarray(relevance) >= threshold
    if rule == "threshold":
        return by_level
    if rule not in ("instance", "both"):
        raise ValueError(f"rule: expected 'threshold', 'instance' or 'both', got {rule!r}")
    if surface is None:
        raise ValueError("surface: the instance rule needs the per-pixel surface points")
    if box is None:
        inside = np.zeros(by_level.shape, bool)
    else:
        lo, hi = (np.asarray(b, np.float32) for b in box)
        with np.errstate(invalid="ignore"):
            inside = np.all((surface >= lo) & (surface <= hi), axis=-1)
    return inside if rule == "instance" else inside & by_level
