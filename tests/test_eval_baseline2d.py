"""The per-frame 2D baseline and the shared decision rule on a synthetic frame."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from o2vmap.eval.baseline2d import DEFAULT_RULE, Baseline2D, decide, other_classes, pixel_relevance
from o2vmap.perception import Embedder, MaskSet

_VOCAB = {"mug": 0, "bear": 1, "object": 2, "things": 3, "stuff": 4, "texture": 5}


class _OneHotEmbedder(Embedder):
    """Text -> one-hot of its word; mask features are given by the test."""

    name = "onehot"
    dim = 6

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        return np.eye(self.dim, dtype=np.float32)[[_VOCAB[t] for t in texts]]


def test_pixel_relevance_max_over_scales_and_no_mask() -> None:
    labels = np.array([[[0, -1]], [[1, -1]]], dtype=np.int32)  # (S=2, H=1, W=2)
    rel = np.array([[0.2, 0.9], [0.7, 0.1]], dtype=np.float32)  # (M=2, Q=2)
    out = pixel_relevance(labels, rel)
    assert out.shape == (2, 1, 2)
    np.testing.assert_allclose(out[:, 0, 0], [0.7, 0.9])
    np.testing.assert_allclose(out[:, 0, 1], [0.0, 0.0])
    with pytest.raises(ValueError, match="mask_relevancy"):
        pixel_relevance(np.full((1, 1, 1), 5, np.int32), rel)


def test_decide_argmax_and_threshold() -> None:
    rel = np.array([[[0.9, 0.4, 0.6]], [[0.6, 0.45, 0.7]]], dtype=np.float32)
    arg = decide(rel, "argmax", 0.5)
    assert arg[0, 0].tolist() == [True, False, False]
    assert arg[1, 0].tolist() == [False, False, True]
    thr = decide(rel, "threshold", 0.5)
    assert thr[0, 0].tolist() == [True, False, True] and thr[1, 0].tolist() == [True, False, True]
    with pytest.raises(ValueError, match="rule"):
        decide(rel, "nope")


def test_decide_classes_lets_a_pixel_be_none_of_the_queries() -> None:
    # rows: query "table", query "robot", then the scene's other class "floor"
    rel = np.array([[[0.9, 0.6, 0.3, 0.55]], [[0.2, 0.7, 0.2, 0.52]], [[0.1, 0.95, 0.4, 0.6]]], np.float32)
    out = decide(rel, "classes", 0.5, num_queries=2)
    assert out.shape == (2, 1, 4)
    # pixel 0: table wins; pixel 1: the floor wins (none); pixel 2: nothing beats the negatives; pixel 3: the floor
    assert out[0, 0].tolist() == [True, False, False, False] and not out[1].any()
    # the closed-set rule over the queries alone gives the floor pixels to some query
    closed = decide(rel, "argmax", 0.5, num_queries=2)
    assert closed[0, 0].tolist() == [True, False, False, True] and closed[1, 0].tolist() == [False, True, False, False]
    assert decide(rel, "threshold", 0.5, num_queries=2).shape == (2, 1, 4)
    # without other classes, classes and argmax agree
    np.testing.assert_array_equal(decide(rel[:2], "classes"), decide(rel[:2], "argmax"))
    assert DEFAULT_RULE == "classes"
    with pytest.raises(ValueError, match="num_queries"):
        decide(rel, "classes", 0.5, num_queries=4)


def test_other_classes_are_those_no_query_names() -> None:
    queries = [("table", ["table"]), ("something to drink from", ["mug", "cup"])]
    names = ["cup", "floor", "mug", "table", "wall", "floor"]
    assert other_classes(queries, names) == ["floor", "wall"]
    assert other_classes([("floor", ["rug"])], ["floor", "rug"]) == []  # a query's text names its class too


def test_baseline_on_synthetic_frame() -> None:
    h, w = 20, 30
    mug = np.zeros((h, w), bool)
    mug[2:8, 2:10] = True
    bear = np.zeros((h, w), bool)
    bear[10:18, 15:28] = True
    wall = ~(mug | bear)
    masks = MaskSet.from_masks(np.stack([mug, bear, wall]), np.array([0.9, 0.9, 0.5]))
    feats = np.zeros((3, 6), np.float32)
    feats[0, 0] = 1.0  # mug
    feats[1, 1] = 1.0  # bear
    feats[2, 2] = 1.0  # "object": no better than the negative
    baseline = Baseline2D(_OneHotEmbedder(), ["mug", "bear"], min_area=1)
    pred = baseline.predict(masks, feats)
    assert pred.shape == (2, h, w)
    assert np.array_equal(pred[0], mug) and np.array_equal(pred[1], bear)
    # a frame without masks predicts nothing
    empty = baseline.predict(MaskSet.empty(h, w), np.zeros((0, 6), np.float32))
    assert not empty.any()
