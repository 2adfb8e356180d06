"""The public 3D protocol's scores: hand-made confusion, perfect prediction, NaN masking, splits, package data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval3d_reference import plain_scores
from o2vmap.eval.classes3d import BUILTIN_PROTOCOLS, Protocol3D, custom_protocol, load_protocol
from o2vmap.eval.protocol3d import confusion_3d, per_class_iou_acc, scores_from_confusion


def _scores(gt: list[int], pred: list[int], names: list[str], **kw: object) -> dict:
    conf = confusion_3d(np.array(gt), np.array(pred), len(names))
    return scores_from_confusion(conf, names, **kw)


def test_hand_made_confusion_has_the_known_iou_and_accuracy() -> None:
    # class a: 4 vertices, 3 right, 1 called b; class b: 2 vertices, both right; class c: 2 vertices, 1 right,
    # 1 without prediction; one ignored vertex predicted a (it counts nowhere).
    gt = [0, 0, 0, 0, 1, 1, 2, 2, -1]
    pred = [0, 0, 0, 1, 1, 1, 2, -1, 0]
    out = _scores(gt, pred, ["a", "b", "c"])
    # a: TP 3, FN 1, FP 0 -> IoU 3/4, Acc 3/4; b: TP 2, FN 0, FP 1 -> IoU 2/3, Acc 1; c: TP 1, FN 1 -> 1/2, 1/2
    pc = out["per_class"]
    assert pc["a"]["iou"] == pytest.approx(0.75) and pc["a"]["acc"] == pytest.approx(0.75)
    assert pc["b"]["iou"] == pytest.approx(2 / 3) and pc["b"]["acc"] == pytest.approx(1.0)
    assert pc["c"]["iou"] == pytest.approx(0.5) and pc["c"]["acc"] == pytest.approx(0.5)
    assert out["miou"] == pytest.approx((0.75 + 2 / 3 + 0.5) / 3)
    assert out["macc"] == pytest.approx((0.75 + 1.0 + 0.5) / 3)
    assert out["fmiou"] == pytest.approx((4 * 0.75 + 2 * 2 / 3 + 2 * 0.5) / 8)
    assert out["fmacc"] == pytest.approx((4 * 0.75 + 2 * 1.0 + 2 * 0.5) / 8)
    assert pc["a"]["gt_vertices"] == 4 and pc["b"]["pred_vertices"] == 3 and pc["c"]["pred_vertices"] == 1


def test_prediction_equal_to_ground_truth_scores_one() -> None:
    rng = np.random.default_rng(0)
    gt = rng.integers(-1, 7, size=500)
    out = scores_from_confusion(confusion_3d(gt, gt, 7), [f"c{i}" for i in range(7)])
    assert out["miou"] == 1.0 and out["macc"] == 1.0 and out["fmiou"] == 1.0 and out["fmacc"] == 1.0


def test_classes_absent_from_ground_truth_and_prediction_do_not_count() -> None:
    names = ["a", "b", "c", "d"]
    gt = [0, 0, 1, 1]
    pred = [0, 0, 1, 2]  # c predicted once (absent from gt: IoU 0, counted); d nowhere: NaN, not counted
    out = _scores(gt, pred, names)
    assert out["per_class"]["d"]["iou"] is None and out["per_class"]["d"]["acc"] is None
    assert out["per_class"]["c"]["iou"] == 0.0 and out["per_class"]["c"]["acc"] == 0.0
    assert out["scored_classes"] == 3
    assert out["miou"] == pytest.approx((1.0 + 0.5 + 0.0) / 3)
    iou, acc, _ = per_class_iou_acc(confusion_3d(np.array(gt), np.array(pred), 4))
    assert math.isnan(iou[3]) and math.isnan(acc[3])
    empty = _scores([-1, -1], [0, 1], names)  # nothing scored: the means are None, not 0
    assert empty["miou"] is None and empty["fmiou"] is None


def test_ignored_classes_are_left_out_of_the_means() -> None:
    out = _scores([0, 1, 1], [0, 0, 1], ["a", "b"], ignore=[0])
    assert out["per_class"]["a"]["iou"] is None
    assert out["miou"] == pytest.approx(0.5)


def test_metric_matches_a_plain_loop_implementation() -> None:
    rng = np.random.default_rng(3)
    for trial in range(20):
        num = int(rng.integers(1, 12))
        gt = rng.integers(-1, num, size=int(rng.integers(0, 400)))
        pred = np.where(rng.random(gt.size) < 0.5, gt, rng.integers(-1, num, size=gt.size))
        pred = np.where(pred < 0, -1, pred)
        ours = scores_from_confusion(confusion_3d(gt, pred, num), [str(i) for i in range(num)])
        ref = plain_scores(gt.tolist(), pred.tolist(), num)
        for key in ("miou", "macc", "fmiou", "fmacc"):
            if ref[key] is None:
                assert ours[key] is None, (trial, key)
            else:
                assert ours[key] == pytest.approx(ref[key], abs=1e-12), (trial, key)


def test_replica_head_common_tail_are_the_thirds_of_the_class_list() -> None:
    replica = load_protocol("replica")
    assert replica.num_classes == 51
    assert replica.splits["head"] == tuple(range(17))
    assert replica.splits["common"] == tuple(range(17, 34))
    assert replica.splits["tail"] == tuple(range(34, 51))
    # a prediction right on the head classes only: head 1.0, common and tail 0.0 (where present)
    gt = np.repeat(np.arange(51), 3)
    pred = np.where(gt < 17, gt, 0)
    out = scores_from_confusion(confusion_3d(gt, pred, 51), replica.class_names, splits=replica.splits)
    assert out["splits"]["common"]["miou"] == 0.0 and out["splits"]["tail"]["miou"] == 0.0
    assert out["splits"]["common"]["classes"][0] == "tv-stand" and out["splits"]["tail"]["classes"][-1] == "switch"
    assert 0.0 < out["splits"]["head"]["miou"] < 1.0  # class 0 (wall) also takes every wrong vertex
    # a split with only absent classes is None (NaN-masked), not 0
    gt2 = np.arange(17)
    out2 = scores_from_confusion(confusion_3d(gt2, gt2, 51), replica.class_names, splits=replica.splits)
    assert out2["splits"]["head"]["miou"] == 1.0 and out2["splits"]["tail"]["miou"] is None


def test_builtin_protocol_lists_match_their_sources() -> None:
    replica = load_protocol("replica")
    raw_names = replica.extra["raw_class_names"]
    for name, raw in zip(replica.class_names, replica.raw_ids, strict=True):
        assert raw_names[str(raw)] == name  # the id map agrees with Replica's class names
    assert replica.class_names[:3] == ("wall", "ceiling", "floor") and replica.raw_ids[:3] == (93, 31, 40)
    assert sorted(replica.extra["class_popularity"]) == list(range(51))
    s20 = load_protocol("scannet20")
    assert s20.num_classes == 21 and s20.class_names[-1] == "background" and s20.raw_ids[-1] is None
    assert s20.raw_ids[:3] == (1, 2, 3) and s20.raw_ids[19] == 39 and s20.class_names[19] == "furniture"
    s200 = load_protocol("scannet200")
    assert s200.num_classes == 200 and s200.raw_ids[0] == 1 and s200.raw_ids[-1] == 1191
    assert s200.class_names[-1] == "mattress" and len(set(s200.class_names)) == 200
    for name in BUILTIN_PROTOCOLS:
        assert load_protocol(name).source.startswith("tberriel/OVO (MIT licence")


def test_raw_ids_map_to_classes_and_everything_else_is_ignored() -> None:
    replica = load_protocol("replica")
    out = replica.classes_of_raw(np.array([93, 79, 1, -1, -2, 256, 0, 9999]))
    assert out.tolist() == [0, 50, -1, -1, -1, -1, -1, -1]
    s20 = load_protocol("scannet20")
    assert s20.classes_of_raw(np.array([0, 1, 39, 13, 40])).tolist() == [-1, 0, 19, -1, -1]
    with pytest.raises(ValueError, match="no dataset ids"):
        custom_protocol(["a"]).classes_of_raw(np.array([0]))


def test_bad_protocols_and_matrices_are_refused() -> None:
    with pytest.raises(ValueError, match="protocol: expected one of"):
        load_protocol("kitti")
    with pytest.raises(ValueError, match="repeats"):
        custom_protocol(["a", "b", "a"])
    with pytest.raises(ValueError, match="empty"):
        Protocol3D("x", ())
    with pytest.raises(ValueError, match="outside"):
        Protocol3D("x", ("a",), splits={"head": (3,)})
    with pytest.raises(ValueError, match="same length"):
        confusion_3d(np.zeros(3, int), np.zeros(2, int), 2)
    with pytest.raises(ValueError):
        confusion_3d(np.array([2]), np.array([0]), 2)
    with pytest.raises(ValueError, match="expected shape"):
        scores_from_confusion(np.zeros((2, 2), np.int64), ["a", "b"])
