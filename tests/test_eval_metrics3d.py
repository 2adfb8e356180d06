"""3D voxel metrics on a hand-made voxel labelling."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap.eval.metrics3d import (
    VoxelVotes,
    confusion_matrix,
    evaluate_voxels,
    semantic_scores,
)


def test_majority_votes_and_ignored_voxels() -> None:
    votes = VoxelVotes(num_classes=2)
    # leaf 5: class 0 x3, class 1 x1 -> 0; leaf 7: no class x2, class 1 x1 -> ignored; leaf 9: tie class1/none -> ignored
    votes.add(np.array([5, 5, 5, 5, 7, 7, 7, -1]), np.array([0, 0, 1, 0, -1, -1, 1, 0]))
    votes.add(np.array([9, 9, 3]), np.array([1, -1, 1]))
    leaves, labels = votes.labels()
    assert leaves.tolist() == [3, 5, 7, 9]
    assert labels.tolist() == [1, 0, -1, -1]
    with pytest.raises(ValueError, match="labels"):
        votes.add(np.array([1]), np.array([2]))


def test_semantic_scores_known_values() -> None:
    names = ["a", "b", "c"]
    target = np.array([0, 0, 0, 0, 1, 1, -1, 2])
    pred = np.array([0, 0, 0, 1, 1, 0, 2, -1])  # last voxel: no prediction (a miss)
    # a: tp 3, fn 1, fp 1 -> iou 3/5, acc 3/4; b: tp 1, fn 1, fp 1 -> 1/3, acc 1/2; c: tp 0, fn 1 -> 0, acc 0
    out = semantic_scores(target, pred, names)
    assert out["voxels"] == 7
    assert out["miou"] == pytest.approx((3 / 5 + 1 / 3 + 0) / 3)
    assert out["macc"] == pytest.approx((3 / 4 + 1 / 2 + 0) / 3)
    assert out["fwiou"] == pytest.approx(4 / 7 * 3 / 5 + 2 / 7 * 1 / 3)
    assert out["per_class"]["c"] == {"iou": 0.0, "acc": 0.0, "voxels": 1}
    conf = confusion_matrix(target, pred, 3)
    assert conf.shape == (3, 4) and conf[2, 3] == 1


def test_semantic_scores_class_absent_from_gt_and_empty() -> None:
    out = semantic_scores(np.array([0, 0]), np.array([0, 1]), ["a", "b"])
    assert out["per_class"]["b"]["iou"] is None  # no GT voxels: not averaged (its false positive hurts "a")
    assert out["miou"] == pytest.approx(0.5)
    empty = semantic_scores(np.array([-1]), np.array([0]), ["a"])
    assert empty["miou"] is None and empty["voxels"] == 0


def test_evaluate_voxels_argmax_relevance() -> None:
    votes = VoxelVotes(2)
    votes.add(np.array([10, 11, 12, 13]), np.array([0, 1, 1, -1]))
    rel = {
        "mug": (np.array([10, 11, 12, 13, 99]), np.array([0.9, 0.2, 0.7, 0.5, 0.1])),
        "bear": (np.array([10, 11, 13, 99]), np.array([0.1, 0.8, 0.5, 0.9])),
    }
    out = evaluate_voxels(votes, lambda text: rel[text], ["mug", "bear"], template="{}")
    # leaf 10 -> mug (right); 11 -> bear (right); 12 -> mug (wrong: gt bear); 13 ignored
    assert out["voxels"] == 3 and out["unscored_voxels"] == 0
    assert out["per_class"]["mug"]["iou"] == pytest.approx(1 / 2)
    assert out["per_class"]["bear"]["iou"] == pytest.approx(1 / 2)
    assert out["template"] == "{}"


def test_evaluate_voxels_unscored_count_as_misses() -> None:
    votes = VoxelVotes(1)
    votes.add(np.array([1, 2]), np.array([0, 0]))
    out = evaluate_voxels(votes, lambda text: (np.array([1]), np.array([0.9])), ["mug"])
    assert out["unscored_voxels"] == 1 and out["miou"] == pytest.approx(0.5)


def test_volume_weighting_counts_a_split_leaf_as_its_parent() -> None:
    # one 16 cm "table" leaf, and a split leaf: eight 8 cm children, one of them wrong ("mug" on the table)
    votes = VoxelVotes(2)
    leaves = np.arange(9)
    votes.add(leaves, np.zeros(9, dtype=np.int64))  # all table in the ground truth
    rel = {"table": (leaves, np.array([0.9] * 8 + [0.1])), "mug": (leaves, np.array([0.1] * 8 + [0.9]))}
    volume = np.array([0.16**3] + [0.08**3] * 8)
    weighted = evaluate_voxels(votes, lambda text: rel[text], ["table", "mug"], leaf_volume=lambda ids: volume[ids])
    plain = evaluate_voxels(votes, lambda text: rel[text], ["table", "mug"])
    assert plain["weighting"] == "leaf" and plain["per_class"]["table"]["iou"] == pytest.approx(8 / 9)
    assert weighted["weighting"] == "volume" and weighted["voxels"] == 9
    assert weighted["per_class"]["table"]["iou"] == pytest.approx(15 / 16)  # 1 + 7/8 of 2 parent volumes
    assert weighted["per_leaf"]["miou"] == pytest.approx(plain["miou"])
    with pytest.raises(ValueError, match="weights"):
        semantic_scores(np.array([0]), np.array([0]), ["a"], weights=np.array([-1.0]))
