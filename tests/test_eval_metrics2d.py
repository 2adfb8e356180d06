"""Per-query 2D IoU on hand-made masks with known IoU."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap.eval.metrics2d import Query, QueryIoU, intersection_union, mask_iou, query_targets, scene_queries


def _box(h: int, w: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[y0:y1, x0:x1] = True
    return m


def test_mask_iou_known_values() -> None:
    a = _box(10, 10, 0, 4, 0, 4)  # 16 px
    b = _box(10, 10, 2, 6, 2, 6)  # 16 px, overlap 4
    assert mask_iou(a, b) == pytest.approx(4 / 28)
    assert mask_iou(a, a) == 1.0
    assert mask_iou(a, np.zeros_like(a)) == 0.0  # empty prediction
    assert mask_iou(np.zeros_like(a), a) == 0.0  # empty ground truth, false positives
    assert mask_iou(np.zeros_like(a), np.zeros_like(a)) is None  # both empty: undefined


def test_intersection_union_batched_and_shape_check() -> None:
    pred = np.stack([_box(6, 6, 0, 2, 0, 2), _box(6, 6, 0, 6, 0, 6)])
    gt = np.stack([_box(6, 6, 0, 2, 0, 3), np.zeros((6, 6), bool)])
    inter, union = intersection_union(pred, gt)
    assert inter.tolist() == [4, 0] and union.tolist() == [6, 36]
    with pytest.raises(ValueError, match="pred"):
        intersection_union(pred, gt[:1])


def test_pooled_iou_counts_absent_frames() -> None:
    score = QueryIoU(["mug", "bear"])
    z = np.zeros((8, 8), bool)
    mug = _box(8, 8, 0, 4, 0, 4)  # 16 px
    # frame 1: mug predicted exactly; bear absent and not predicted
    score.add(np.stack([mug, z]), np.stack([mug, z]))
    # frame 2: mug absent but 8 px predicted (false positives); bear absent, not predicted
    score.add(np.stack([_box(8, 8, 0, 2, 0, 4), z]), np.stack([z, z]))
    # frame 3: mug present, nothing predicted (empty prediction)
    score.add(np.stack([z, z]), np.stack([mug, z]))
    per_query = score.per_query()
    assert per_query["mug"] == pytest.approx(16 / (16 + 8 + 16))
    assert per_query["bear"] is None  # never visible, never predicted: undefined, left out of the mean
    assert score.mean_iou() == pytest.approx(16 / 40)
    frame_mean = score.frame_mean()
    assert frame_mean["mug"] == pytest.approx(0.5)  # frames 1 and 3 only (gt present)
    summary = score.summary()
    assert summary["frames"] == 3 and summary["frames_present"] == {"mug": 2, "bear": 0}


def test_query_iou_rejects_wrong_query_count_and_duplicates() -> None:
    with pytest.raises(ValueError, match="unique"):
        QueryIoU(["a", "a"])
    score = QueryIoU(["a"])
    with pytest.raises(ValueError, match="pred"):
        score.add(np.zeros((2, 3, 3), bool), np.zeros((2, 3, 3), bool))


def test_query_targets_union_of_classes() -> None:
    inst = np.array([[0, 1, 2], [3, 3, 9]], dtype=np.int32)
    objects = {1: {"class": "mug"}, 2: {"class": "cup"}, 3: {"class": "table"}}
    queries = [Query("drinkware", ("mug", "cup")), Query("table", ("table",))]
    t = query_targets(inst, objects, queries)
    assert t[0].tolist() == [[False, True, True], [False, False, False]]
    assert t[1].tolist() == [[False, False, False], [True, True, False]]  # id 9 has no class: background


def test_scene_queries_default_one_per_class() -> None:
    objects = {1: {"class": "mug"}, 2: {"class": "table"}, 3: {"class": "mug"}}
    assert scene_queries([], objects) == [Query("mug", ("mug",)), Query("table", ("table",))]
    given = scene_queries([{"text": "cups", "classes": ["mug"]}], objects)
    assert given == [Query("cups", ("mug",))]
    with pytest.raises(ValueError, match="text"):
        scene_queries([{"classes": ["mug"]}], objects)
