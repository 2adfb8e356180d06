"""Per-query 2D IoU over frames, as in O2V-Mapping's table 1.

For each text query of a scene (``gt/queries.json``; by default one query per ground-truth class), the ground
truth of a frame is the union of the instances whose class is one of the query's classes, and the prediction is a
boolean mask of the same frame. Over all evaluated frames the IoU of a query is **pooled**:

    IoU_q = sum_f |P_f & G_f| / sum_f |P_f | G_f|

How frames where the object is absent count: a frame with an empty ground truth adds its predicted pixels to the
union (false positives are penalised) and nothing to the intersection; a frame where prediction and ground truth
are both empty adds nothing. A query whose union stays empty over every frame (never visible, never predicted)
has no defined IoU: it is reported as ``None`` and left out of the scene mean. The scene's ``mean_iou`` is the
mean of the defined per-query IoUs.

A second statistic, ``frame_mean``, is kept for reference: the mean of per-frame IoUs over the frames where the
ground truth is not empty (frames without the object are not counted at all there).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Query:
    """One evaluation query."""

    text: str
    """The text given to the method."""
    classes: tuple[str, ...]
    """Ground-truth classes whose instances make up the query's target."""


def scene_queries(queries: Sequence[Mapping[str, object]], objects: Mapping[int, Mapping[str, object]]) -> list[Query]:
    """The queries of a scene: ``gt/queries.json`` entries, or one per ground-truth class when there are none.

    Args:
        queries: ``[{"text": ..., "classes": [...]}, ...]`` (may be empty).
        objects: Instance id -> ``{"class": name, ...}``.

    Returns:
        The queries, in file order (or sorted class order for the default).

    Raises:
        ValueError: If an entry has no text or no classes.
    """
    if not queries:
        return [Query(name, (name,)) for name in sorted({str(o["class"]) for o in objects.values()})]
    out = []
    for i, entry in enumerate(queries):
        text = entry.get("text")
        classes = entry.get("classes") or ([text] if isinstance(text, str) else None)
        if not isinstance(text, str) or not text:
            raise ValueError(f"queries[{i}] has no 'text'")
        if not isinstance(classes, (list, tuple)) or not classes:
            raise ValueError(f"queries[{i}] ({text!r}) has no 'classes'")
        out.append(Query(text, tuple(str(c) for c in classes)))
    return out


def query_targets(
    instances: np.ndarray, objects: Mapping[int, Mapping[str, object]], queries: Sequence[Query]
) -> np.ndarray:
    """Ground-truth masks of each query in one frame.

    Args:
        instances: Integer ``(H, W)`` instance ids, 0 = none.
        objects: Instance id -> ``{"class": name}``; ids not listed count as background.
        queries: The queries.

    Returns:
        bool ``(Q, H, W)``: pixels of instances whose class is one of the query's classes.

    Raises:
        ValueError: If ``instances`` is not a 2-D integer array.
    """
    inst = np.asarray(instances)
    if inst.ndim != 2 or not np.issubdtype(inst.dtype, np.integer):
        raise ValueError(f"instances must be an integer (H, W) array, got {inst.dtype} {inst.shape}")
    top = int(max(inst.max(initial=0), max(objects, default=0))) + 1
    out = np.zeros((len(queries), *inst.shape), dtype=bool)
    safe = np.clip(inst, 0, None)
    for q, query in enumerate(queries):  # per query, vectorised over pixels
        lut = np.zeros(top, dtype=bool)
        ids = [int(i) for i, o in objects.items() if str(o["class"]) in query.classes and 0 < int(i) < top]
        lut[ids] = True
        out[q] = lut[safe]
    return out


def intersection_union(pred: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel counts of intersection and union of boolean masks over their last two axes.

    Args:
        pred: bool ``(..., H, W)``.
        target: bool ``(..., H, W)``, same shape.

    Returns:
        int64 ``(...)`` intersections and unions.

    Raises:
        ValueError: On a shape mismatch.
    """
    pred = np.asarray(pred, dtype=bool)
    target = np.asarray(target, dtype=bool)
    if pred.shape != target.shape or pred.ndim < 2:
        raise ValueError(f"pred {pred.shape} and target {target.shape} must be equal shapes (..., H, W)")
    inter = np.logical_and(pred, target).sum(axis=(-2, -1), dtype=np.int64)
    union = np.logical_or(pred, target).sum(axis=(-2, -1), dtype=np.int64)
    return inter, union


def mask_iou(pred: np.ndarray, target: np.ndarray) -> float | None:
    """IoU of two boolean masks; None when both are empty (undefined).

    Args:
        pred: bool ``(H, W)``.
        target: bool ``(H, W)``.

    Returns:
        ``|pred & target| / |pred | target|``, or None if the union is empty.
    """
    inter, union = intersection_union(pred, target)
    return None if int(union) == 0 else float(inter) / float(union)


class QueryIoU:
    """Accumulates the pooled per-query IoU over frames (see the module docstring for the counting rules)."""

    def __init__(self, texts: Sequence[str]) -> None:
        """Start empty.

        Args:
            texts: Query texts, one per row of the masks given to :meth:`add`.

        Raises:
            ValueError: If texts repeat.
        """
        self.texts = list(texts)
        if len(set(self.texts)) != len(self.texts):
            raise ValueError(f"query texts must be unique, got {self.texts}")
        count = len(self.texts)
        self.intersection = np.zeros(count, dtype=np.int64)
        self.union = np.zeros(count, dtype=np.int64)
        self.frame_iou_sum = np.zeros(count, dtype=np.float64)
        self.frames_present = np.zeros(count, dtype=np.int64)
        self.frames = 0

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        """Add one frame.

        Args:
            pred: bool ``(Q, H, W)`` predicted masks, one per query.
            target: bool ``(Q, H, W)`` ground-truth masks.

        Raises:
            ValueError: On a shape mismatch or the wrong number of queries.
        """
        if np.ndim(pred) != 3 or np.shape(pred)[0] != len(self.texts):
            raise ValueError(f"pred must be ({len(self.texts)}, H, W), got {np.shape(pred)}")
        inter, union = intersection_union(pred, target)
        self.intersection += inter
        self.union += union
        present = np.asarray(target, dtype=bool).any(axis=(1, 2))
        self.frame_iou_sum += np.where(present, inter / np.maximum(union, 1), 0.0)
        self.frames_present += present
        self.frames += 1

    def per_query(self) -> dict[str, float | None]:
        """Pooled IoU of each query; None where the union is empty over all frames."""
        return {
            t: (float(i) / float(u) if u > 0 else None)
            for t, i, u in zip(self.texts, self.intersection, self.union, strict=True)
        }

    def frame_mean(self) -> dict[str, float | None]:
        """Mean per-frame IoU over frames where the query's ground truth is present; None if never present."""
        return {
            t: (float(s) / float(n) if n > 0 else None)
            for t, s, n in zip(self.texts, self.frame_iou_sum, self.frames_present, strict=True)
        }

    def mean_iou(self) -> float | None:
        """Mean of the defined pooled per-query IoUs; None if none is defined."""
        return _mean(self.per_query().values())

    def summary(self) -> dict[str, object]:
        """JSON-ready results: ``mean_iou``, ``per_query``, ``frame_mean``, ``frames_present``, ``frames``."""
        frame_mean = self.frame_mean()
        return {
            "mean_iou": self.mean_iou(),
            "per_query": self.per_query(),
            "frame_mean": frame_mean,
            "mean_frame_iou": _mean(frame_mean.values()),
            "frames_present": {t: int(n) for t, n in zip(self.texts, self.frames_present, strict=True)},
            "frames": self.frames,
        }


def _mean(values: object) -> float | None:
    defined = [float(v) for v in values if v is not None]  # type: ignore[attr-defined]
    return float(np.mean(defined)) if defined else None
