"""The scores of the public 3D protocol (OVO's): confusion matrix over ground-truth vertices, IoU and accuracy.

Given, per ground-truth vertex, its class (-1 = ignored: unlabelled, or a class the protocol does not score) and
the predicted class (-1 = no prediction):

- the confusion matrix ``M[g, p]`` counts the vertices of ground-truth class ``g`` predicted ``p``; it has C + 1
  columns, the last one for "no prediction" (a miss of class ``g``, a false positive of no class);
- per class: ``TP = M[c, c]``, ``FN = sum_p M[c, p] - TP``, ``FP = sum_g M[g, c] - TP``; ``IoU = TP / (TP + FP +
  FN)`` and ``Acc = TP / (TP + FN)`` (0 when TP + FN = 0 but FP > 0); both are NaN when ``TP + FP + FN = 0``:
  a class absent from the scene's ground truth and from its prediction does not count;
- ``miou`` / ``macc``: mean over the scored classes (all but the ``ignore`` ones) that are not NaN;
  ``fmiou`` / ``fmacc``: the same, weighted by each class's ground-truth vertex count;
- each named split (Replica: ``head``, ``common``, ``tail``): mIoU and mAcc over its classes, NaN-masked alike.

This is OVO's ``eval_utils.iou_acc_from_confmat`` / ``eval_semantics`` rule. Confusion matrices of several scenes
add up (``sum`` them, then :func:`scores_from_confusion`), which is how a dataset-level number is formed. One
difference on purpose: OVO's script turns ground-truth ids outside its id map into -1 (skipped for ScanNet, whose
ignore list is [-1], but not for Replica, whose list is [51]) and leaves unclassified predictions at -1, and numpy's
negative indexing then counts them in the last class's row or column; here such vertices are ignored (ground
truth) or counted as misses without a false positive (prediction).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from o2vmap.eval.metrics3d import confusion_matrix


def confusion_3d(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """Confusion counts ``M[gt, pred]`` of the vertices with ``gt >= 0``.

    Args:
        gt: int ``(V,)`` ground-truth class per vertex, -1 = ignored.
        pred: int ``(V,)`` predicted class per vertex, -1 = none.
        num_classes: C.

    Returns:
        int64 ``(C, C + 1)``; column C counts vertices without a prediction.

    Raises:
        ValueError: Shapes differ, or a class outside ``[-1, C)``.
    """
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape or gt.ndim != 1:
        raise ValueError(f"gt {gt.shape} and pred {pred.shape} must be 1-D of the same length")
    if gt.size and gt.min() < -1:
        raise ValueError(f"gt: class indices must be >= -1, got {gt.min()}")
    return confusion_matrix(gt, pred, num_classes)


def per_class_iou_acc(confusion: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IoU, accuracy and ground-truth count of every class of a ``(C, C + 1)`` confusion matrix.

    Returns:
        ``(iou, acc, gt_count)``: float64 ``(C,)`` each; IoU and accuracy are NaN where TP + FP + FN = 0.
    """
    conf = np.asarray(confusion, dtype=np.int64)
    if conf.ndim != 2 or conf.shape[1] != conf.shape[0] + 1:
        raise ValueError(f"confusion: expected shape (C, C + 1), got {conf.shape}")
    num = conf.shape[0]
    tp = np.diag(conf[:, :num]).astype(np.float64)
    gt_count = conf.sum(axis=1).astype(np.float64)
    fn = gt_count - tp
    fp = conf[:, :num].sum(axis=0).astype(np.float64) - tp
    union = tp + fp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
        acc = np.where(union > 0, tp / np.maximum(tp + fn, 1.0), np.nan)
    return iou, acc, gt_count


def _masked_mean(values: np.ndarray, weights: np.ndarray | None = None) -> float | None:
    ok = ~np.isnan(values)
    if not ok.any():
        return None
    if weights is None:
        return float(values[ok].mean())
    w = weights[ok]
    if w.sum() <= 0:
        return None
    return float((values[ok] * w).sum() / w.sum())


def scores_from_confusion(
    confusion: np.ndarray,
    class_names: Sequence[str],
    ignore: Iterable[int] = (),
    splits: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, object]:
    """The protocol's scores of a confusion matrix (see the module docstring).

    Args:
        confusion: int ``(C, C + 1)`` from :func:`confusion_3d` (or a sum of them).
        class_names: The C class names.
        ignore: Class indices not scored (their vertices should already be ignored in the matrix).
        splits: Named class subsets to score on their own.

    Returns:
        ``{"miou", "macc", "fmiou", "fmacc", "scored_classes", "per_class": {name: {"iou", "acc", "gt_vertices",
        "pred_vertices"}}, "splits": {name: {"miou", "macc", "classes"}}}``; means are fractions in ``[0, 1]``
        or None when no class counts; a class's ``iou`` / ``acc`` is None (JSON null) where it is NaN.
    """
    conf = np.asarray(confusion, dtype=np.int64)
    num = len(class_names)
    if conf.shape != (num, num + 1):
        raise ValueError(f"confusion: expected shape ({num}, {num + 1}) for {num} classes, got {conf.shape}")
    iou, acc, gt_count = per_class_iou_acc(conf)
    pred_count = conf[:, :num].sum(axis=0)
    ignored = {int(i) for i in ignore}
    scored = np.array([c not in ignored for c in range(num)], dtype=bool)
    s_iou, s_acc, s_w = iou[scored], acc[scored], gt_count[scored]

    def value(x: float) -> float | None:
        return None if np.isnan(x) else float(x)

    per_class = {
        str(name): {
            "iou": value(iou[c]) if scored[c] else None,
            "acc": value(acc[c]) if scored[c] else None,
            "gt_vertices": int(gt_count[c]),
            "pred_vertices": int(pred_count[c]),
        }
        for c, name in enumerate(class_names)
    }
    split_scores: dict[str, object] = {}
    for split, members in (splits or {}).items():
        idx = np.array([int(i) for i in members if scored[int(i)]], dtype=np.int64)
        split_scores[split] = {
            "miou": _masked_mean(iou[idx]) if idx.size else None,
            "macc": _masked_mean(acc[idx]) if idx.size else None,
            "classes": [str(class_names[i]) for i in idx],
        }
    return {
        "miou": _masked_mean(s_iou),
        "macc": _masked_mean(s_acc),
        "fmiou": _masked_mean(s_iou, s_w),
        "fmacc": _masked_mean(s_acc, s_w),
        "scored_classes": int((~np.isnan(s_iou)).sum()),
        "per_class": per_class,
        "splits": split_scores,
    }
