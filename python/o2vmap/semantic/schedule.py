"""Which frames to perceive: every n-th, or those that see surface the perceived frames have not seen well.

The novelty of a frame is the share of its image (cells of a ``stride`` pixel grid) whose measured depth lands in
a base voxel that no perceived frame has seen *well* yet. A base voxel counts as seen well for a point of the new
frame when a perceived frame saw it

- from no farther than ``distance_ratio`` times the new point's distance (camera center to point), and
- squarely enough: not only at an incidence angle above ``max_angle_deg`` while the new frame sees it below
  that angle (the angle between the viewing ray and the surface normal, :func:`o2vmap.geometry.incidence_cosines`).

Points in voxels not allocated yet (new surface) are new. "Seen" means in view of a perceived frame, whether or not
a mask covered it (a view in which the segmenter found nothing is not worth repeating). What the perceived frames
saw is kept per base voxel id (ids are stable and append-only): the nearest distance and the best incidence cosine
(:class:`Coverage`, filled when a perceived frame is integrated, from a grid dense enough that every voxel in view
gets a sample, :func:`record_stride`); frames submitted to perception but not integrated yet count through their
own :class:`ViewCoverage`.

Decisions (:func:`decide`): ``every``: perceive frame positions ``0, n, 2n, ...``; ``novelty``: perceive the first
frame, then a frame when at least ``min_gap`` frames followed the last perceived one and its novelty reaches
``threshold``, or when ``max_gap`` frames followed it (0: no maximum); a frame without measured depth is not
perceived. Under backpressure (:func:`pick_replacement`), a newer frame replaces the queued one it beats by most.

Everything here is array code over the strided points (no loop over pixels or voxels); the plain reference is
:mod:`o2vmap.reference.novelty` (tests).
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from o2vmap.geometry import backproject_depth
from o2vmap.geometry.incidence import incidence_cosines

PERCEIVE_REASONS: tuple[str, ...] = ("every", "first", "novel", "max_gap")
"""Why a frame was perceived: the every-n-th rule, the first frame, its novelty, the maximum gap."""
SKIP_REASONS: tuple[str, ...] = ("not_every", "min_gap", "seen", "no_depth", "busy")
"""Why not: not an n-th frame, too soon after the last perceived one, nothing new enough, no measured depth,
perception busy and the queued frame adds more."""


@dataclass(frozen=True)
class NoveltyRule:
    """The thresholds of the novelty rule (the mapper builds it from ``perception.novelty``)."""

    threshold: float = 0.2
    """Perceive when at least this share of the image is new (``[0, 1]``)."""
    min_gap: int = 3
    """At least this many frames after the last perceived one (1: consecutive frames may be perceived)."""
    max_gap: int = 30
    """Perceive at the latest this many frames after the last perceived one, new or not (0: no maximum)."""
    distance_ratio: float = 2.0
    """A voxel seen only from farther than this times the new distance counts as new (>= 1)."""
    max_angle_deg: float = 75.0
    """A voxel seen only at an incidence angle above this counts as new to a frame seeing it below it."""
    stride: int = 8
    """Pixel grid step of the points novelty is measured on."""

    @property
    def min_cosine(self) -> float:
        """``cos(max_angle_deg)``."""
        return math.cos(math.radians(self.max_angle_deg))


@dataclass(frozen=True)
class FrameView:
    """What a frame sees, on the strided pixel grid: its measured points, their distances and incidence."""

    points: npt.NDArray[np.float32]
    """``(N, 3)`` world points of the measured grid cells."""
    distance: npt.NDArray[np.float32]
    """``(N,)`` distance from the camera center, meters."""
    cosine: npt.NDArray[np.float32]
    """``(N,)`` incidence cosine in ``[0, 1]``; NaN where the normal is unknown (a depth edge, the border)."""
    cells: int
    """Cells of the grid (measured or not): the denominator of the novelty share."""


def frame_view(
    depth: npt.NDArray[np.floating],
    K: npt.ArrayLike,
    pose: npt.ArrayLike,
    *,
    stride: int = 8,
    depth_min: float = 0.05,
    depth_max: float = 12.0,
) -> FrameView:
    """The strided view of a frame (:class:`FrameView`).

    Args:
        depth: ``(H, W)`` float depth, meters.
        K: ``(3, 3)`` intrinsics.
        pose: ``(4, 4)`` camera-to-world.
        stride: Pixel grid step.
        depth_min: Nearest measured depth.
        depth_max: Farthest measured depth.

    Returns:
        The view.
    """
    points, pixels = backproject_depth(depth, K, pose, stride=stride, depth_min=depth_min, depth_max=depth_max)
    grid = incidence_cosines(depth, K, stride=stride, depth_min=depth_min, depth_max=depth_max)
    width = depth.shape[1]
    cosine = grid[pixels // width // stride, pixels % width // stride]
    center = np.asarray(pose, np.float64)[:3, 3]
    distance = np.linalg.norm(points.astype(np.float64) - center, axis=1).astype(np.float32)
    return FrameView(points, distance, cosine.astype(np.float32), int(grid.size))


def record_stride(
    depth: npt.NDArray[np.floating], K: npt.ArrayLike, voxel_size: float, stride: int, depth_max: float
) -> int:
    """The grid step a perceived frame is recorded at: at most ``stride``, and fine enough for every voxel in view.

    Fine enough: the samples on the frame's farthest measured surface are at most one voxel apart.

    Args:
        depth: ``(H, W)`` float depth, meters.
        K: ``(3, 3)`` intrinsics.
        voxel_size: Edge of a base voxel, meters.
        stride: The novelty grid's step (the largest step returned).
        depth_max: Farthest depth taken as measured.

    Returns:
        The step, in ``[1, stride]``.
    """
    with np.errstate(invalid="ignore"):
        measured = depth[np.isfinite(depth) & (depth > 0) & (depth <= depth_max)]
    if measured.size == 0:
        return int(stride)
    k = np.asarray(K, np.float64)
    step = voxel_size * min(k[0, 0], k[1, 1]) / float(measured.max())
    return int(max(1, min(int(stride), math.floor(step))))


def seen_well(
    seen_distance: npt.NDArray[np.floating],
    seen_cosine: npt.NDArray[np.floating],
    distance: npt.NDArray[np.floating],
    cosine: npt.NDArray[np.floating],
    rule: NoveltyRule,
) -> npt.NDArray[np.bool_]:
    """Whether a voxel seen from ``seen_distance`` at ``seen_cosine`` (inf: never) is seen well for a new point.

    Args:
        seen_distance: ``(N,)`` nearest distance a perceived frame saw each point's voxel from (inf: never).
        seen_cosine: ``(N,)`` best incidence cosine it was seen at.
        distance: ``(N,)`` the new points' distances.
        cosine: ``(N,)`` the new points' incidence cosines (NaN: unknown, no angle test).
        rule: The thresholds.

    Returns:
        ``(N,)`` bool.
    """
    close = seen_distance <= rule.distance_ratio * distance
    c = rule.min_cosine
    with np.errstate(invalid="ignore"):
        better_angle = (seen_cosine < c) & (cosine >= c)
    return close & ~better_angle


class Coverage:
    """What the integrated perceived frames saw, per base voxel id: nearest distance and best incidence cosine."""

    def __init__(self) -> None:
        """An empty record (nothing seen)."""
        self._distance = np.full(0, np.inf, np.float32)
        self._cosine = np.zeros(0, np.float32)

    @property
    def seen_voxels(self) -> int:
        """Base voxels seen by a perceived frame."""
        return int(np.isfinite(self._distance).sum())

    def add(
        self, ids: npt.NDArray[np.integer], distance: npt.NDArray[np.floating], cosine: npt.NDArray[np.floating]
    ) -> None:
        """Record a perceived frame's points (ids < 0, voxels that could not be allocated, are skipped)."""
        ids = np.asarray(ids, np.int64)
        keep = ids >= 0
        ids = ids[keep]
        if ids.size == 0:
            return
        top = int(ids.max()) + 1
        if top > self._distance.size:
            size = max(top, 2 * self._distance.size)
            self._distance = np.concatenate([self._distance, np.full(size - self._distance.size, np.inf, np.float32)])
            self._cosine = np.concatenate([self._cosine, np.zeros(size - self._cosine.size, np.float32)])
        np.minimum.at(self._distance, ids, np.asarray(distance, np.float32)[keep])
        cos = np.nan_to_num(np.asarray(cosine, np.float32)[keep], nan=0.0)  # unknown angle: as if grazing
        np.maximum.at(self._cosine, ids, cos)

    def lookup(self, ids: npt.NDArray[np.integer]) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(distance, cosine)`` seen for each id (inf and 0 for ids never seen or < 0)."""
        ids = np.asarray(ids, np.int64)
        known = (ids >= 0) & (ids < self._distance.size)
        safe = np.where(known, ids, 0)
        if self._distance.size == 0:
            return np.full(ids.shape, np.inf, np.float32), np.zeros(ids.shape, np.float32)
        return (
            np.where(known, self._distance[safe], np.float32(np.inf)).astype(np.float32),
            np.where(known, self._cosine[safe], np.float32(0.0)).astype(np.float32),
        )

    def to_state(self) -> dict[str, str]:
        """The record as JSON-able data: ``distance`` and ``cosine``, base64 of little-endian float32 per voxel id."""
        return {
            "distance": base64.b64encode(self._distance.astype("<f4").tobytes()).decode("ascii"),
            "cosine": base64.b64encode(self._cosine.astype("<f4").tobytes()).decode("ascii"),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Coverage:
        """The record :meth:`to_state` wrote.

        Raises:
            ValueError: Not base64 of float32 arrays of one length, a distance that is NaN or negative, or a
                cosine outside ``[0, 1]`` (the message names the part).
        """
        arrays = []
        for key in ("distance", "cosine"):
            text = state.get(key) if isinstance(state, Mapping) else None
            if not isinstance(text, str):
                raise ValueError(f"{key}: expected base64 text of float32 values, got {type(text).__name__}")
            try:
                raw = base64.b64decode(text.encode("ascii"), validate=True)
            except (ValueError, UnicodeEncodeError) as exc:
                raise ValueError(f"{key}: not base64 ({exc})") from None
            if len(raw) % 4:
                raise ValueError(f"{key}: {len(raw)} bytes is not a whole number of float32 values")
            arrays.append(np.frombuffer(raw, "<f4").astype(np.float32))
        distance, cosine = arrays
        if distance.size != cosine.size:
            raise ValueError(f"cosine: {cosine.size} values for {distance.size} distances")
        if np.isnan(distance).any() or (distance < 0).any():
            raise ValueError("distance: expected values >= 0 (inf: never seen)")
        if not ((cosine >= 0) & (cosine <= 1)).all():
            raise ValueError("cosine: expected values in [0, 1]")
        out = cls()
        out._distance, out._cosine = distance, cosine
        return out

    @classmethod
    def from_map(cls, voxel_map: Any) -> Coverage:
        """A record of what a (loaded) map already holds: every base voxel with a semantically observed leaf.

        The distance and angle it was seen at are not in the map: such voxels count as seen from distance 0,
        squarely (so they are not new to any frame).
        """
        out = cls()
        if int(voxel_map.num_leaves) == 0:
            return out
        dim = int(voxel_map.config["feature_dim"])
        leaf_ids, _, observed = voxel_map.text_scores(np.ones((1, dim), np.float32))
        leaf_ids = np.asarray(leaf_ids, np.int64)[np.asarray(observed).any(axis=1)]
        if leaf_ids.size == 0:
            return out
        base_of_node = np.asarray(voxel_map.nodes()[3], np.int64)
        ids = np.unique(base_of_node[leaf_ids])
        out.add(ids, np.zeros(ids.size, np.float32), np.ones(ids.size, np.float32))
        return out


class ViewCoverage:
    """What one frame submitted to perception (not integrated yet) sees, per base voxel id."""

    def __init__(
        self, ids: npt.NDArray[np.integer], distance: npt.NDArray[np.floating], cosine: npt.NDArray[np.floating]
    ) -> None:
        """Reduce a frame's points to their voxels (nearest distance, best cosine per id; ids < 0 skipped)."""
        ids = np.asarray(ids, np.int64)
        keep = ids >= 0
        ids, distance = ids[keep], np.asarray(distance, np.float32)[keep]
        cosine = np.nan_to_num(np.asarray(cosine, np.float32)[keep], nan=0.0)
        order = np.argsort(ids, kind="stable")
        ids, distance, cosine = ids[order], distance[order], cosine[order]
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if ids.size else np.zeros(0, np.int64)
        self.ids = ids[starts]
        self.distance = np.minimum.reduceat(distance, starts) if ids.size else np.zeros(0, np.float32)
        self.cosine = np.maximum.reduceat(cosine, starts) if ids.size else np.zeros(0, np.float32)

    def lookup(self, ids: npt.NDArray[np.integer]) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(distance, cosine)`` this view saw each id at (inf and 0 where it did not see it)."""
        ids = np.asarray(ids, np.int64)
        if self.ids.size == 0:
            return np.full(ids.shape, np.inf, np.float32), np.zeros(ids.shape, np.float32)
        pos = np.clip(np.searchsorted(self.ids, ids), 0, self.ids.size - 1)
        hit = (self.ids[pos] == ids) & (ids >= 0)
        return (
            np.where(hit, self.distance[pos], np.float32(np.inf)).astype(np.float32),
            np.where(hit, self.cosine[pos], np.float32(0.0)).astype(np.float32),
        )


def novelty(
    view: FrameView, ids: npt.NDArray[np.integer], seen: Sequence[Coverage | ViewCoverage], rule: NoveltyRule
) -> float | None:
    """Share of the frame's grid cells whose point is new to every record in ``seen``; None without depth.

    Args:
        view: The frame's view.
        ids: ``(N,)`` base voxel id of each of its points (-1: not allocated, new).
        seen: What the perceived frames saw (the integrated ones' :class:`Coverage`, the pending ones'
            :class:`ViewCoverage`).
        rule: The thresholds.

    Returns:
        The novelty in ``[0, 1]``, or None when the frame has no measured point.
    """
    if view.points.shape[0] == 0 or view.cells == 0:
        return None
    ids = np.asarray(ids, np.int64)
    new = ids < 0
    old = np.zeros(ids.shape, bool)
    for record in seen:
        d, c = record.lookup(ids)
        old |= seen_well(d, c, view.distance, view.cosine, rule)
    return float(np.count_nonzero(new | ~old)) / float(view.cells)


@dataclass(frozen=True)
class Decision:
    """Whether to perceive a frame, and why (a name of :data:`PERCEIVE_REASONS` or :data:`SKIP_REASONS`)."""

    perceive: bool
    reason: str


def decide(
    schedule: Literal["every", "novelty"],
    position: int,
    since_last: int | None,
    score: float | None,
    every: int,
    rule: NoveltyRule,
) -> Decision:
    """The schedule's decision for one frame (before backpressure, see :func:`pick_replacement`).

    Args:
        schedule: ``every`` or ``novelty``.
        position: Frames the mapper added before this one.
        since_last: Frames since the last perceived one (1: the previous frame was perceived); None when this
            mapper perceived none yet.
        score: The frame's :func:`novelty` (None: no measured depth).
        every: ``n`` of the every-n-th rule.
        rule: The novelty thresholds.

    Returns:
        The decision.
    """
    if schedule == "every":
        return Decision(True, "every") if position % every == 0 else Decision(False, "not_every")
    if score is None:
        return Decision(False, "no_depth")
    if since_last is None:
        return Decision(True, "first")
    if since_last < rule.min_gap:
        return Decision(False, "min_gap")
    if score >= rule.threshold:
        return Decision(True, "novel")
    if rule.max_gap and since_last >= rule.max_gap:
        return Decision(True, "max_gap")
    return Decision(False, "seen")


def pick_replacement(new_scores: Sequence[float], queued_scores: Sequence[float]) -> int | None:
    """Which queued frame a newer one replaces under backpressure: the one it beats by most, if any.

    Args:
        new_scores: The newer frame's novelty when queued frame ``i`` is left out of what was seen.
        queued_scores: Queued frame ``i``'s novelty against the same (all seen but itself).

    Returns:
        The index of the queued frame to replace, or None (the newer frame adds no more than any of them).
    """
    gains = [n - q for n, q in zip(new_scores, queued_scores, strict=True)]
    if not gains:
        return None
    best = int(np.argmax(gains))
    return best if gains[best] > 0 else None
