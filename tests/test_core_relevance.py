"""Leaf text relevance of ``o2vmap._core.VoxelMap`` against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.reference import relevance as ref

D, S, M = 24, 3, 12


def built_map(precision: str = "f32") -> VoxelMap:
    rng = np.random.default_rng(0)
    vm = VoxelMap(feature_dim=D, num_scales=S, feature_precision=precision, split_min_pixels=2)
    n = 3000
    pts = rng.uniform(-0.6, 0.6, (n, 3)).astype(np.float32)
    lab = rng.integers(-1, M, (S, n)).astype(np.int32)
    lab[2, : n // 2] = -1  # half of the points have nothing at scale 2
    feats = rng.normal(size=(M, D)).astype(np.float32)
    vm.integrate_points(pts, lab, feats, rng.uniform(0.1, 1, M).astype(np.float32), 0)
    vm.allocate_points(np.array([[5.0, 5.0, 5.0]], np.float32))  # a leaf without any observation
    return vm


@pytest.mark.parametrize("precision", ["f32", "f16"])
def test_text_scores_match_numpy(precision: str) -> None:
    vm = built_map(precision)
    rng = np.random.default_rng(1)
    text = rng.normal(size=(4, D)).astype(np.float32)
    ids, cos, obs = vm.text_scores(text)
    fids, fused, fobs = vm.fused_features()
    np.testing.assert_array_equal(ids, fids)
    np.testing.assert_array_equal(ids, vm.leaf_ids())
    np.testing.assert_array_equal(obs, fobs)
    assert cos.shape == (4, len(ids), S) and cos.dtype == np.float32
    assert not obs.all() and obs.any()
    want = ref.text_scores(fused, fobs, text)
    np.testing.assert_allclose(cos, want, atol=1e-5)
    assert np.isneginf(cos[:, ~obs]).all()
    assert not np.isnan(cos).any()


def test_relevance_matches_numpy() -> None:
    vm = built_map()
    rng = np.random.default_rng(2)
    text = rng.normal(size=(3, D)).astype(np.float32)
    neg = rng.normal(size=(4, D)).astype(np.float32)
    ids, rel, best = vm.relevance(text, neg)
    _, fused, obs = vm.fused_features()
    want_rel, want_best = ref.relevance(fused, obs, text, neg)
    assert rel.shape == (3, len(ids)) and best.dtype == np.int64
    np.testing.assert_allclose(rel, want_rel, atol=1e-5)
    np.testing.assert_array_equal(best, want_best)
    none = ~obs.any(axis=1)
    assert none.any()
    assert (rel[:, none] == 0).all() and (best[:, none] == -1).all()
    assert ((rel >= 0) & (rel <= 1)).all()


def test_fused_from_queues_matches_map() -> None:
    vm = built_map()
    ids, fused, obs = vm.fused_features()
    leaf = int(ids[obs[:, 0]][0])
    f, w, _ = vm.queue(leaf, 0)
    got, ok = ref.fused_from_queues(f[None], w[None], np.array([len(w)]))
    assert ok[0]
    np.testing.assert_allclose(got[0], fused[list(ids).index(leaf), 0], atol=1e-5)


def test_empty_map_and_bad_inputs() -> None:
    vm = VoxelMap(feature_dim=D, num_scales=S)
    text = np.ones((2, D), np.float32)
    ids, cos, obs = vm.text_scores(text)
    assert ids.shape == (0,) and cos.shape == (2, 0, S) and obs.shape == (0, S)
    ids, rel, best = vm.relevance(text, text)
    assert rel.shape == (2, 0) and best.shape == (2, 0)
    with pytest.raises(TypeError, match="text_features"):
        vm.text_scores(text.astype(np.float64))
    with pytest.raises(ValueError, match="text_features"):
        vm.text_scores(np.ones((2, D + 1), np.float32))
    with pytest.raises(ValueError, match="text_features"):
        vm.text_scores(np.zeros((1, D), np.float32))
    bad = text.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="text_features"):
        vm.relevance(bad, text)
    with pytest.raises(ValueError, match="negative_features"):
        vm.relevance(text, np.zeros((0, D), np.float32))
    with pytest.raises(ValueError, match="negative_features"):
        vm.relevance(text, np.ones((2, 3), np.float32))
