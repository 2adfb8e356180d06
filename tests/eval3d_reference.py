"""A second, plain implementation of the public 3D protocol's metric (loops, dicts), for the eval-3d tests.

Written from the protocol's definition (OVO's ``eval_utils``), independently of ``o2vmap.eval.protocol3d``:
count (gt, pred) pairs of vertices with gt >= 0; per class TP, FP, FN; IoU and Acc NaN where TP + FP + FN = 0;
means over the non-NaN classes, f-means weighted by the ground-truth counts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def plain_scores(gt: Sequence[int], pred: Sequence[int], num_classes: int) -> dict[str, object]:
    pairs: dict[tuple[int, int], int] = {}
    for g, p in zip(gt, pred, strict=True):
        if g < 0:
            continue
        pairs[(g, p)] = pairs.get((g, p), 0) + 1
    ious, accs, weights = [], [], []
    for c in range(num_classes):
        tp = pairs.get((c, c), 0)
        gt_c = sum(n for (g, _), n in pairs.items() if g == c)
        pred_c = sum(n for (_, p), n in pairs.items() if p == c)
        fn = gt_c - tp
        fp = pred_c - tp
        denom = tp + fp + fn
        if denom == 0:
            ious.append(math.nan)
            accs.append(math.nan)
        else:
            ious.append(tp / denom)
            accs.append(tp / (tp + fn) if tp + fn > 0 else 0.0)
        weights.append(gt_c)

    def mean(values: list[float], w: list[int] | None = None) -> float | None:
        keep = [i for i, v in enumerate(values) if not math.isnan(v)]
        if not keep:
            return None
        if w is None:
            return sum(values[i] for i in keep) / len(keep)
        total = sum(w[i] for i in keep)
        return sum(values[i] * w[i] for i in keep) / total if total else None

    return {
        "miou": mean(ious),
        "macc": mean(accs),
        "fmiou": mean(ious, weights),
        "fmacc": mean(accs, weights),
        "iou": ious,
        "acc": accs,
    }
