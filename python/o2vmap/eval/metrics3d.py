"""3D semantic metrics over leaf voxels: mIoU, mAcc and frequency-weighted mIoU.

Ground truth of a leaf voxel: every evaluated frame's valid depth pixels are back-projected to world points and
looked up in the map's leaves; each pixel votes for its ground-truth class (index into the scene's class list) or
for "no class" (instance 0 or an instance without a class). A voxel takes the class with the most votes; voxels
where "no class" has the most votes (ties included) are ignored, as are voxels no pixel lands in.

Prediction: for each class name ``c`` of the scene's class list, the method's voxel relevance to
``PROMPT_TEMPLATE.format(c)``; a voxel's label is the argmax over classes.

Scores over the ignored-free voxels: IoU_c = TP / (TP + FP + FN), Acc_c = TP / (TP + FN); ``miou`` and ``macc``
average over the classes with at least one ground-truth voxel; ``fwiou`` = sum_c freq_c IoU_c with freq_c the
share of ground-truth voxels of class c.

Weighting: with ``leaf_volume`` (:func:`evaluate_voxels`; the runner passes it) each voxel counts by its volume, so
a leaf split into 8 children still weighs what it did whole and the scores do not depend on how finely the map
splits at boundaries (the same reason the public protocol samples leaves on a grid, :mod:`o2vmap.eval.labels3d`);
the per-leaf counts (every leaf one vote, which over-weights the many small boundary leaves of a finely split map)
are kept under ``per_leaf``. Without it every voxel counts once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

PROMPT_TEMPLATE = "{}"
"""Text given to the method for a class name (embedders apply their own sentence templates on top)."""


class VoxelVotes:
    """Accumulates ground-truth class votes of pixels per leaf voxel (see the module docstring)."""

    def __init__(self, num_classes: int) -> None:
        """Start empty.

        Args:
            num_classes: Size of the scene's class list.
        """
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self._keys: list[np.ndarray] = []

    def add(self, leaf_ids: np.ndarray, labels: np.ndarray) -> None:
        """Add pixel votes.

        Args:
            leaf_ids: int ``(N,)`` leaf of each pixel, -1 = outside the map (dropped).
            labels: int ``(N,)`` class index of each pixel, -1 = no class.
        """
        leaf_ids = np.asarray(leaf_ids, dtype=np.int64).reshape(-1)
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        if leaf_ids.shape != labels.shape:
            raise ValueError(f"leaf_ids {leaf_ids.shape} and labels {labels.shape} must match")
        if labels.size and (labels.min() < -1 or labels.max() >= self.num_classes):
            raise ValueError(f"labels must be in [-1, {self.num_classes}), got [{labels.min()}, {labels.max()}]")
        ok = leaf_ids >= 0
        keys = leaf_ids[ok] * (self.num_classes + 1) + (labels[ok] + 1)
        uniq, counts = np.unique(keys, return_counts=True)
        self._keys.append(np.stack([uniq, counts], axis=1))

    def labels(self) -> tuple[np.ndarray, np.ndarray]:
        """Majority class of each voted leaf.

        Returns:
            ``(leaf_ids, labels)``: int64 ``(L,)`` ascending leaves and int64 ``(L,)`` class index, -1 = ignored
            ("no class" has the most votes, ties included).
        """
        if not self._keys:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        allk = np.concatenate(self._keys)
        uniq, inverse = np.unique(allk[:, 0], return_inverse=True)
        counts = np.bincount(inverse, weights=allk[:, 1]).astype(np.int64)
        leaf = uniq // (self.num_classes + 1)
        bin_ = uniq % (self.num_classes + 1)
        leaves, leaf_index = np.unique(leaf, return_inverse=True)
        table = np.zeros((leaves.size, self.num_classes + 1), dtype=np.int64)
        table[leaf_index, bin_] = counts
        best = np.argmax(table, axis=1)  # ties go to the lowest bin: "no class" (bin 0) wins ties
        return leaves, best - 1


def confusion_matrix(
    target: np.ndarray, pred: np.ndarray, num_classes: int, weights: np.ndarray | None = None
) -> np.ndarray:
    """Confusion counts ``M[gt, pred]`` over entries with ``target >= 0``.

    Args:
        target: int ``(N,)`` ground-truth classes, -1 = ignored.
        pred: int ``(N,)`` predicted classes in ``[0, num_classes)``, or -1 = no prediction (last column).
        num_classes: Number of classes C.
        weights: float ``(N,)`` non-negative weight of each entry; None: each counts 1.

    Returns:
        ``(C, C + 1)`` (int64 counts, float64 sums of weights with ``weights``); column C counts voxels without a
        prediction.
    """
    target = np.asarray(target, dtype=np.int64).reshape(-1)
    pred = np.asarray(pred, dtype=np.int64).reshape(-1)
    if target.shape != pred.shape:
        raise ValueError(f"target {target.shape} and pred {pred.shape} must match")
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if weights.shape != target.shape or np.any(~np.isfinite(weights)) or np.any(weights < 0):
            raise ValueError(f"weights must be finite and >= 0 with shape {target.shape}, got {weights.shape}")
    keep = target >= 0
    if np.any((target[keep] >= num_classes) | (pred[keep] < -1) | (pred[keep] >= num_classes)):
        raise ValueError(f"target must be < {num_classes} and pred in [-1, {num_classes})")
    cols = num_classes + 1
    flat = target[keep] * cols + np.where(pred[keep] < 0, num_classes, pred[keep])
    if weights is None:
        return np.bincount(flat, minlength=num_classes * cols).reshape(num_classes, cols)
    return np.bincount(flat, weights=weights[keep], minlength=num_classes * cols).reshape(num_classes, cols)


def semantic_scores(
    target: np.ndarray, pred: np.ndarray, class_names: Sequence[str], weights: np.ndarray | None = None
) -> dict[str, object]:
    """mIoU, mAcc and frequency-weighted mIoU of voxel labels.

    Args:
        target: int ``(N,)`` ground-truth class per voxel, -1 = ignored.
        pred: int ``(N,)`` predicted class per voxel, -1 = none (counts as a miss).
        class_names: The class list (defines C).
        weights: float ``(N,)`` weight of each voxel (e.g. its volume); None: each voxel counts once.

    Returns:
        ``{"miou", "macc", "fwiou", "voxels", "per_class": {name: {"iou", "acc", "voxels"}}}``; the means are
        None when no voxel is labelled; ``voxels`` counts voxels whatever the weights.
    """
    num = len(class_names)
    conf = confusion_matrix(target, pred, num, weights)
    counted = confusion_matrix(target, pred, num).sum(axis=1)
    tp = np.diag(conf[:, :num]).astype(np.float64)
    gt_count = conf.sum(axis=1).astype(np.float64)
    pred_count = conf[:, :num].sum(axis=0).astype(np.float64)
    union = gt_count + pred_count - tp
    present = gt_count > 0
    iou = np.where(union > 0, tp / np.where(union > 0, union, 1.0), 0.0)
    acc = np.where(present, tp / np.where(present, gt_count, 1.0), 0.0)
    total = gt_count.sum()
    per_class = {
        str(name): {
            "iou": float(iou[c]) if present[c] else None,
            "acc": float(acc[c]) if present[c] else None,
            "voxels": int(counted[c]),
        }
        for c, name in enumerate(class_names)
    }
    if total == 0:
        return {"miou": None, "macc": None, "fwiou": None, "voxels": 0, "per_class": per_class}
    return {
        "miou": float(iou[present].mean()),
        "macc": float(acc[present].mean()),
        "fwiou": float((gt_count / total * iou).sum()),
        "voxels": int(counted.sum()),
        "per_class": per_class,
    }


def predict_labels(relevancy: np.ndarray) -> np.ndarray:
    """Argmax class of each voxel from relevance ``(C, L)`` (one row per class)."""
    rel = np.asarray(relevancy)
    if rel.ndim != 2 or rel.shape[0] == 0:
        raise ValueError(f"relevancy must be (C, L) with C >= 1, got {rel.shape}")
    return np.argmax(rel, axis=0).astype(np.int64)


def evaluate_voxels(
    votes: VoxelVotes,
    relevance_of: Callable[[str], tuple[np.ndarray, np.ndarray]],
    class_names: Sequence[str],
    template: str = PROMPT_TEMPLATE,
    leaf_volume: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, object]:
    """3D scores of one method.

    Args:
        votes: Ground-truth votes gathered on the method's own leaves.
        relevance_of: Text -> ``(leaf_ids (L,), relevancy (L,))`` of the method's map.
        class_names: The scene's class list (order of ``votes``' class indices).
        template: Prompt template applied to each class name.
        leaf_volume: Leaf ids -> their volumes: each voxel then counts by its volume (see the module docstring);
            None: each counts once.

    Returns:
        :func:`semantic_scores`' dict plus ``"template"``, ``"weighting"`` (``"volume"`` or ``"leaf"``),
        ``"unscored_voxels"`` (labelled voxels the map gave no relevance for; they count as misses) and, with
        ``leaf_volume``, ``"per_leaf"``: ``miou``, ``macc``, ``fwiou`` with every leaf counted once.
    """
    leaves, target = votes.labels()
    keep = target >= 0
    leaves, target = leaves[keep], target[keep]
    rel = np.full((len(class_names), leaves.size), -np.inf, dtype=np.float64)
    scored = np.zeros(leaves.size, dtype=bool)
    for c, name in enumerate(class_names):  # per class, vectorised over voxels
        ids, values = relevance_of(template.format(name))
        ids = np.asarray(ids, dtype=np.int64)
        pos = np.searchsorted(leaves, ids)
        if leaves.size == 0:
            break
        pos = np.clip(pos, 0, leaves.size - 1)
        hit = leaves[pos] == ids
        rel[c, pos[hit]] = np.asarray(values, dtype=np.float64).reshape(-1)[hit]
        scored[pos[hit]] = True
    pred = predict_labels(rel) if leaves.size else np.zeros(0, dtype=np.int64)
    pred = np.where(scored, pred, -1)
    weights = None if leaf_volume is None else np.asarray(leaf_volume(leaves), dtype=np.float64).reshape(-1)
    out = semantic_scores(target, pred, class_names, weights)
    out["template"] = template
    out["weighting"] = "leaf" if weights is None else "volume"
    out["unscored_voxels"] = int((~scored).sum())
    if weights is not None:
        per_leaf = semantic_scores(target, pred, class_names)
        out["per_leaf"] = {key: per_leaf[key] for key in ("miou", "macc", "fwiou")}
    return out
