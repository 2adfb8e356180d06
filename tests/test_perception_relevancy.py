from __future__ import annotations

import math

import numpy as np
import pytest

from o2vmap.perception import DEFAULT_NEGATIVES, relevancy


def test_relevancy_equals_hand_computed_value() -> None:
    feature = np.array([[1.0, 0.0, 0.0]])
    positive = np.array([[0.6, 0.8, 0.0]])  # cos 0.6
    negatives = np.array([[0.0, 1.0, 0.0], [0.8, 0.0, 0.6]])  # cos 0.0 and 0.8
    # min over negatives of exp(10*0.6) / (exp(10*0.6) + exp(10*cos_n)): the 0.8 negative wins
    expected = math.exp(6.0) / (math.exp(6.0) + math.exp(8.0))
    got = relevancy(feature, positive, negatives)
    assert got.shape == (1, 1) and got.dtype == np.float32
    assert got[0, 0] == pytest.approx(expected, rel=1e-6)
    assert expected == pytest.approx(0.11920292, rel=1e-6)


def test_relevancy_shapes_normalisation_and_symmetry() -> None:
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(5, 8))
    text = rng.normal(size=(3, 8))
    neg = rng.normal(size=(4, 8))
    got = relevancy(feats, text, neg)
    assert got.shape == (5, 3)
    np.testing.assert_allclose(relevancy(feats * 7.0, text * 0.1, neg * 3.0), got, rtol=1e-6)
    # a query identical to a negative gives exactly 0.5 (or less, if another negative is closer)
    same = relevancy(feats, neg[:1], neg)
    assert (same <= 0.5 + 1e-6).all()
    assert len(DEFAULT_NEGATIVES) == 4


def test_relevancy_bad_dimensions() -> None:
    with pytest.raises(ValueError, match="text_features"):
        relevancy(np.ones((2, 4)), np.ones((1, 5)), np.ones((1, 4)))
    with pytest.raises(ValueError, match="negative_features"):
        relevancy(np.ones((2, 4)), np.ones((1, 4)), np.ones((0, 4)))
