"""Plain numpy reference of the retrieval map of object instances (``VoxelMap.observe_instances`` etc.).

Rule (units: meters for positions and ``distance_eps``, 1/m for scores and ``alpha``): a candidate ``j``
with unit feature ``f_j`` and centroid ``c_j`` is scored against every instance ``i`` as
``s_i = cos(f_i, f_j) / max(|c_i - c_j|, distance_eps)``; it merges into the best-scoring instance (ties:
lowest id) when ``s_i > alpha``, else it opens the next id. Candidates with fewer than ``max(min_points, 1)``
points are skipped. Candidates of one call are processed in order, each seeing the instances as updated by
the ones before.

On merge (float64 arithmetic, stored as float32), with ``w_j = n_j * confidence_j``:
``f_i <- normalise(W_i f_i + w_j f_j)`` (``f_i + f_j`` when both weights are 0), ``W_i <- W_i + w_j``,
``c_i <- (N_i c_i + n_j c_j) / (N_i + n_j)``, extent ``<-`` union of boxes, ``N_i <- N_i + n_j``,
first/last frame ``<-`` min/max with the frame, observations ``+1``.

Candidate geometry from points: the centroid is the mean; the extent per axis spans the 2nd to the 98th
percentile (linear interpolation between order statistics, numpy's default ``np.quantile``).

The loop over candidates is inherent to the rule (each depends on the previous); everything per point and
per instance is vectorised.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from o2vmap.reference.relevance import lerf

EXTENT_QUANTILE = 0.02
"""Lower quantile of the robust per-axis extent (the upper corner uses ``1 - EXTENT_QUANTILE``)."""


def candidate_boxes(
    point_offsets: npt.NDArray[np.int64], points: npt.NDArray[np.float32]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Centroid and robust extent of each candidate's points (CSR), vectorised over all points.

    Args:
        point_offsets: ``(M + 1,)`` offsets into ``points``; candidate ``j`` owns rows
            ``offsets[j]:offsets[j+1]``.
        points: ``(N, 3)`` points in meters.

    Returns:
        ``(centroids (M, 3), extent_min (M, 3), extent_max (M, 3), point_counts (M,))``; rows of empty
        candidates are zero.
    """
    offsets = np.asarray(point_offsets, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.diff(offsets)
    m = counts.shape[0]
    owner = np.repeat(np.arange(m), counts)
    safe = np.maximum(counts, 1)
    centroids = np.stack([np.bincount(owner, weights=pts[:, a], minlength=m) for a in range(3)], axis=1)
    centroids = centroids / safe[:, None]
    lo = np.zeros((m, 3))
    hi = np.zeros((m, 3))
    nonempty = counts > 0
    for axis in range(3):  # three axes, not a loop over points
        order = np.lexsort((pts[:, axis], owner))
        sorted_vals = pts[order, axis]
        for q, out in ((EXTENT_QUANTILE, lo), (1.0 - EXTENT_QUANTILE, hi)):
            pos = q * (safe - 1).astype(np.float64)
            below = np.floor(pos).astype(np.int64)
            above = np.minimum(below + 1, safe - 1)
            frac = pos - below
            base = offsets[:-1]
            a = sorted_vals[np.where(nonempty, base + below, 0)] if pts.shape[0] else np.zeros(m)
            b = sorted_vals[np.where(nonempty, base + above, 0)] if pts.shape[0] else np.zeros(m)
            out[:, axis] = np.where(nonempty, a + (b - a) * frac, 0.0)
    return (
        centroids.astype(np.float32),
        lo.astype(np.float32),
        hi.astype(np.float32),
        counts.astype(np.int64),
    )


_FIELDS = {
    "features": (lambda d: (d,), np.float32),
    "weights": (lambda d: (), np.float32),
    "centroids": (lambda d: (3,), np.float32),
    "extent_min": (lambda d: (3,), np.float32),
    "extent_max": (lambda d: (3,), np.float32),
    "point_counts": (lambda d: (), np.int64),
    "first_frame": (lambda d: (), np.int64),
    "last_frame": (lambda d: (), np.int64),
    "observations": (lambda d: (), np.int64),
}


def _field(name: str, doc: str) -> property:
    """A read view of the first ``len`` rows of buffer ``name`` (writes go through to the buffer)."""
    return property(lambda self: self._buf[name][: self._n], doc=doc)


def _normalise_rows(x: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
    x = np.asarray(x, dtype=np.float64)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


class RetrievalReference:
    """The instance table and merge rule of ``o2v_core::retrieval`` in numpy.

    Attributes mirror ``VoxelMap.instances()``: ``features (I, D)``, ``weights``, ``centroids``,
    ``extent_min``, ``extent_max``, ``point_counts``, ``first_frame``, ``last_frame``, ``observations``.
    """

    def __init__(self, dim: int, alpha: float = 3.0, distance_eps: float = 0.1, min_points: int = 20) -> None:
        """An empty map for ``dim``-d features; ``alpha`` in 1/m, ``distance_eps`` in m."""
        self.dim = dim
        self.alpha = np.float32(alpha)
        self.distance_eps = np.float32(distance_eps)
        self.min_points = max(int(min_points), 1)
        self._n = 0
        self._buf: dict[str, np.ndarray] = {
            name: np.zeros((16, *shape(dim)), dtype) for name, (shape, dtype) in _FIELDS.items()
        }

    features = _field("features", "Unit features ``(I, D)`` float32.")
    weights = _field("weights", "Accumulated weights (point count x confidence) ``(I,)`` float32.")
    centroids = _field("centroids", "Point-weighted centroids ``(I, 3)`` float32, meters.")
    extent_min = _field("extent_min", "Minimum extent corners ``(I, 3)`` float32.")
    extent_max = _field("extent_max", "Maximum extent corners ``(I, 3)`` float32.")
    point_counts = _field("point_counts", "Total point counts ``(I,)`` int64.")
    first_frame = _field("first_frame", "First frame observed ``(I,)`` int64.")
    last_frame = _field("last_frame", "Last frame observed ``(I,)`` int64.")
    observations = _field("observations", "Merged candidates per instance ``(I,)`` int64.")

    def __len__(self) -> int:
        """Number of instances."""
        return self._n

    def scores(self, feature: npt.NDArray[np.float32], centroid: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """Merge score ``cos / max(dist, eps)`` (1/m) of every instance against a unit feature."""
        cos = self.features.astype(np.float64) @ feature.astype(np.float64)
        dist = np.linalg.norm(self.centroids.astype(np.float64) - centroid.astype(np.float64), axis=1)
        return cos / np.maximum(dist, float(self.distance_eps))

    def observe_boxes(
        self,
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        centroids: npt.NDArray[np.float32],
        extents_min: npt.NDArray[np.float32],
        extents_max: npt.NDArray[np.float32],
        point_counts: npt.NDArray[np.int64],
        frame_index: int,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Observe candidates given their geometry; returns ``(ids (M,), -1 = skipped; merged (M,))``."""
        feats = _normalise_rows(mask_features)
        m = feats.shape[0]
        ids = np.full(m, -1, np.int64)
        merged = np.zeros(m, bool)
        for j in range(m):  # sequential by definition of the rule
            n_j = int(point_counts[j])
            if n_j < self.min_points:
                continue
            f, c = feats[j], np.asarray(centroids[j], np.float32)
            w = float(n_j) * float(mask_confidence[j])
            s = self.scores(f, c)
            best = int(np.argmax(s)) if s.size else -1  # argmax returns the first (lowest id) of ties
            if best >= 0 and s[best] > self.alpha:
                self._merge(best, f, w, c, extents_min[j], extents_max[j], n_j, frame_index)
                ids[j], merged[j] = best, True
            else:
                ids[j] = len(self)
                self._push(f, w, c, extents_min[j], extents_max[j], n_j, frame_index)
        return ids, merged

    def observe_points(
        self,
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        point_offsets: npt.NDArray[np.int64],
        points: npt.NDArray[np.float32],
        frame_index: int,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Observe candidates from their points (CSR); see :func:`candidate_boxes`."""
        c, lo, hi, n = candidate_boxes(point_offsets, points)
        return self.observe_boxes(mask_features, mask_confidence, c, lo, hi, n, frame_index)

    def _push(
        self,
        f: npt.NDArray[np.float32],
        w: float,
        c: npt.ArrayLike,
        lo: npt.ArrayLike,
        hi: npt.ArrayLike,
        n: int,
        frame: int,
    ) -> None:
        """Append a new instance (the next id), doubling the buffers when full."""
        if self._n == self._buf["weights"].shape[0]:
            self._buf = {k: np.concatenate([v, np.zeros_like(v)]) for k, v in self._buf.items()}
        i = self._n
        row = {
            "features": f,
            "weights": w,
            "centroids": c,
            "extent_min": lo,
            "extent_max": hi,
            "point_counts": n,
            "first_frame": frame,
            "last_frame": frame,
            "observations": 1,
        }
        for k, v in row.items():
            self._buf[k][i] = v
        self._n += 1

    def _merge(
        self,
        i: int,
        f: npt.NDArray[np.float32],
        w: float,
        c: npt.ArrayLike,
        lo: npt.ArrayLike,
        hi: npt.ArrayLike,
        n: int,
        frame: int,
    ) -> None:
        """Merge a candidate into instance ``i`` (closed-form updates of the module docstring)."""
        wi = float(self.weights[i])
        a, b = (wi, w) if wi + w > 0 else (1.0, 1.0)
        mixed = a * self.features[i].astype(np.float64) + b * f.astype(np.float64)
        norm = np.linalg.norm(mixed)
        if norm > 0:
            self.features[i] = (mixed / norm).astype(np.float32)
        self.weights[i] = np.float32(wi + w)
        ni = float(self.point_counts[i])
        ci = self.centroids[i].astype(np.float64)
        self.centroids[i] = ((ci * ni + np.asarray(c, np.float64) * n) / (ni + n)).astype(np.float32)
        self.extent_min[i] = np.minimum(self.extent_min[i], lo)
        self.extent_max[i] = np.maximum(self.extent_max[i], hi)
        self.point_counts[i] += n
        self.first_frame[i] = min(self.first_frame[i], frame)
        self.last_frame[i] = max(self.last_frame[i], frame)
        self.observations[i] += 1

    def query(
        self,
        text_features: npt.NDArray[np.float32],
        top_k: int,
        negative_features: npt.NDArray[np.float32] | None = None,
    ) -> tuple[
        npt.NDArray[np.int64],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
    ]:
        """Top-``top_k`` instances per text feature, as ``VoxelMap.query_instances`` returns them.

        Scores are cosines with the normalised text feature, descending, ties by ascending id; each hit's LERF
        relevancy against the normalised negatives (:func:`o2vmap.reference.relevance.lerf`, float64; NaN
        without negatives); rows are padded with id -1, score -inf, NaN boxes and NaN relevancy.
        """
        text = _normalise_rows(text_features).astype(np.float64)
        t = text.shape[0]
        scores = text @ self.features.astype(np.float64).T  # (T, I)
        n = len(self)
        ids = np.full((t, top_k), -1, np.int64)
        out_scores = np.full((t, top_k), -np.inf, np.float32)
        cen = np.full((t, top_k, 3), np.nan, np.float32)
        lo = np.full((t, top_k, 3), np.nan, np.float32)
        hi = np.full((t, top_k, 3), np.nan, np.float32)
        rel = np.full((t, top_k), np.nan, np.float32)
        k = min(top_k, n)
        if k:
            inst = np.broadcast_to(np.arange(n), scores.shape)
            order = np.lexsort((inst, -scores), axis=-1)[:, :k]  # primary: score desc; then id asc
            ids[:, :k] = order
            top = np.take_along_axis(scores, order, axis=1)
            out_scores[:, :k] = top
            cen[:, :k] = self.centroids[order]
            lo[:, :k] = self.extent_min[order]
            hi[:, :k] = self.extent_max[order]
            if negative_features is not None:
                neg = _normalise_rows(negative_features).astype(np.float64)
                cos_neg = np.einsum("nd,tkd->ntk", neg, self.features.astype(np.float64)[order])
                rel[:, :k] = lerf(top, cos_neg)
        return ids, out_scores, cen, lo, hi, rel
