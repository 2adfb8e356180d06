"""The instance list of ``o2vmap export --instances``: boxes and top labels per instance (schema in the README).

Each instance entry keeps the keys it had (``id``, ``centroid``, ``extent_min``, ``extent_max``, ``point_count``,
``observations``, ``first_frame``, ``last_frame``; with a query ``score`` and ``relevancy``) and gains:

- ``aabb``: ``{"min": [x, y, z], "max": [x, y, z]}``, the axis-aligned box of the instance's observed points
  (the retrieval map's extent), metres in the run's world frame;
- ``obb``: ``{"center": [x, y, z], "extent": [a, b, c], "rotation": [[...], [...], [...]]}``, an oriented box of
  the leaf voxels assigned to the instance: its axes are the principal axes of their centres (the columns of
  ``rotation``, right-handed, world from box), ``extent`` the full side lengths along them (grown by one leaf side);
  with fewer than 4 leaves it is the ``aabb`` (``rotation`` = identity); ``"leaves"``: how many it was fitted to;
- ``labels``: the best labels of the label list, ``[{"name", "relevancy"}, ...]``, at most :data:`TOP_LABELS`,
  best first (relevancy: LERF's, of the instance feature to the label's text), empty without a label list.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

TOP_LABELS = 3
"""Labels listed per instance."""


def oriented_box(points: np.ndarray, margin: float = 0.0) -> dict[str, Any] | None:
    """The principal-axes box of ``(N, 3)`` points (None for fewer than 4 points).

    Args:
        points: ``(N, 3)`` positions.
        margin: Added to each side length (e.g. one voxel, since the points are voxel centres).

    Returns:
        ``{"center", "extent", "rotation"}`` as lists (rotation: 3x3, columns = box axes in world coordinates).

    Example:
        >>> box = oriented_box(np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [2, 1, 0], [1, 0.5, 0.2]], float))
        >>> [round(x, 6) for x in sorted(box["extent"])]
        [0.2, 1.0, 2.0]
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if p.shape[0] < 4:
        return None
    mean = p.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((p - mean).T))
    axes = vectors[:, ::-1]  # largest spread first
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    local = (p - mean) @ axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    center = mean + axes @ ((lo + hi) / 2)
    return {"center": center.tolist(), "extent": (hi - lo + margin).tolist(), "rotation": axes.tolist()}


def add_boxes_and_labels(
    items: list[dict[str, Any]],
    leaf_centers: np.ndarray,
    leaf_instance: np.ndarray,
    leaf_sizes: np.ndarray,
    labels: Sequence[str],
    relevancy: np.ndarray,
) -> list[dict[str, Any]]:
    """Add ``aabb``, ``obb`` and ``labels`` to each instance entry (in place; also returned).

    Args:
        items: Instance entries (``id``, ``extent_min``, ``extent_max``, ...).
        leaf_centers: ``(L, 3)`` leaf voxel centres.
        leaf_instance: ``(L,)`` instance id of each leaf (-1 = none).
        leaf_sizes: ``(L,)`` side of each leaf voxel, metres (the largest of an instance's leaves is its oriented box's
            margin: the points are voxel centres).
        labels: The label list.
        relevancy: ``(len(labels), len(items))`` relevancy of each label to each instance (NaN = unknown).

    Returns:
        ``items``.
    """
    order = np.argsort(leaf_instance, kind="stable")
    sorted_ids = leaf_instance[order]
    table = np.asarray(relevancy, np.float64).reshape(len(labels), len(items))
    for k, item in enumerate(items):
        item["aabb"] = {"min": list(item["extent_min"]), "max": list(item["extent_max"])}
        lo, hi = np.searchsorted(sorted_ids, [item["id"], item["id"] + 1])
        rows = order[lo:hi]
        box = oriented_box(leaf_centers[rows], margin=float(leaf_sizes[rows].max()) if rows.size else 0.0)
        if box is None:
            lo_box, hi_box = np.asarray(item["extent_min"]), np.asarray(item["extent_max"])
            box = {"center": ((lo_box + hi_box) / 2).tolist(), "extent": (hi_box - lo_box).tolist()}
            box["rotation"] = np.eye(3).tolist()
        item["obb"] = {**box, "leaves": int(hi - lo)}
        scores = table[:, k]
        ranked = [
            int(i) for i in np.argsort(-np.nan_to_num(scores, nan=-np.inf), kind="stable") if np.isfinite(scores[i])
        ]
        item["labels"] = [{"name": labels[i], "relevancy": float(scores[i])} for i in ranked[:TOP_LABELS]]
    return items
