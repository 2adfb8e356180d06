"""VoxelMap retrieval map (observe_instances, observe_instance_boxes, query_instances) vs numpy."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.reference.retrieval import RetrievalReference, candidate_boxes

D = 32


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _scene(rng: np.random.Generator, objects: int = 12):
    feats = _unit(rng.normal(size=(objects, D)))
    centers = rng.uniform(-3, 3, size=(objects, 3)).astype(np.float32)
    sizes = rng.uniform(0.05, 0.4, size=(objects, 3)).astype(np.float32)
    return feats, centers, sizes


def _frame(rng: np.random.Generator, scene, min_points: int):
    """Noisy observations of a random subset of objects, plus a few tiny masks that must be skipped."""
    feats, centers, sizes = scene
    seen = rng.choice(len(feats), size=rng.integers(1, len(feats)), replace=False)
    # repeat some objects within the frame (two masks of one object in one frame)
    seen = np.concatenate([seen, rng.choice(seen, size=2)])
    m = len(seen)
    f = feats[seen] + rng.normal(scale=0.08, size=(m, D)).astype(np.float32)
    f = (f * rng.uniform(0.5, 2.0, size=(m, 1))).astype(np.float32)  # not unit: the map normalises
    counts = rng.integers(min_points, 400, size=m)
    tiny = rng.random(m) < 0.15
    counts[tiny] = rng.integers(0, min_points, size=tiny.sum())
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    owner = np.repeat(np.arange(m), counts)
    jitter = rng.normal(scale=0.03, size=(m, 3))
    pts = centers[seen][owner] + jitter[owner] + rng.uniform(-1, 1, size=(len(owner), 3)) * sizes[seen][owner]
    conf = rng.uniform(0.0, 1.0, size=m).astype(np.float32)
    return f, conf, offsets, pts.astype(np.float32)


def _assert_same_table(vm: VoxelMap, ref: RetrievalReference) -> None:
    inst = vm.instances()
    assert vm.num_instances == len(ref)
    np.testing.assert_array_equal(inst["ids"], np.arange(len(ref)))
    np.testing.assert_allclose(inst["features"], ref.features, atol=1e-5)
    np.testing.assert_allclose(inst["weights"], ref.weights, rtol=1e-5)
    np.testing.assert_allclose(inst["centroids"], ref.centroids, atol=1e-5)
    np.testing.assert_allclose(inst["extent_min"], ref.extent_min, atol=1e-5)
    np.testing.assert_allclose(inst["extent_max"], ref.extent_max, atol=1e-5)
    for key in ("point_counts", "first_frame", "last_frame", "observations"):
        np.testing.assert_array_equal(inst[key], getattr(ref, key), err_msg=key)
    assert inst["features"].dtype == np.float32 and inst["features"].shape == (len(ref), D)
    assert inst["point_counts"].dtype == np.int64


def test_large_maps_merge_like_the_reference() -> None:
    """Maps of 64+ instances search merge partners through the centroid BVH: the same decisions as the numpy
    reference, which scores every instance."""
    rng = np.random.default_rng(21)
    vm = VoxelMap(feature_dim=D, instance_min_points=20)
    ref = RetrievalReference(D, alpha=3.0, distance_eps=0.1, min_points=20)
    feats, centers, sizes = _scene(rng, objects=150)
    centers *= 4.0  # a 24 m room: many instances, few of them near each other
    merged = 0
    for frame in range(10):
        f, conf, offsets, pts = _frame(rng, (feats, centers, sizes), 20)
        ids, m = vm.observe_instances(f, conf, offsets, pts, frame)
        rids, rm = ref.observe_points(f, conf, offsets, pts, frame)
        np.testing.assert_array_equal(ids, rids)
        np.testing.assert_array_equal(m, rm)
        merged += int(m.sum())
    assert vm.num_instances > 100 and merged > 100
    _assert_same_table(vm, ref)
    # a map loaded from bytes rebuilds the index and keeps merging the same way
    back = VoxelMap.from_bytes(vm.to_bytes())
    f, conf, offsets, pts = _frame(rng, (feats, centers, sizes), 20)
    np.testing.assert_array_equal(
        back.observe_instances(f, conf, offsets, pts, 10)[0], ref.observe_points(f, conf, offsets, pts, 10)[0]
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_points_sequence_matches_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    vm = VoxelMap(feature_dim=D, instance_min_points=20)
    ref = RetrievalReference(D, alpha=3.0, distance_eps=0.1, min_points=20)
    scene = _scene(rng)
    merged_any = created_any = skipped_any = False
    for frame in range(8):
        f, conf, offsets, pts = _frame(rng, scene, 20)
        ids, merged = vm.observe_instances(f, conf, offsets, pts, frame)
        rids, rmerged = ref.observe_points(f, conf, offsets, pts, frame)
        assert ids.dtype == np.int64 and merged.dtype == np.bool_ and ids.shape == (len(conf),)
        np.testing.assert_array_equal(ids, rids)
        np.testing.assert_array_equal(merged, rmerged)
        merged_any |= bool(merged.any())
        created_any |= bool(((ids >= 0) & ~merged).any())
        skipped_any |= bool((ids == -1).any())
        _assert_same_table(vm, ref)
    # the data exercises every branch, and merges are real: far fewer instances than observed masks
    assert merged_any and created_any and skipped_any
    assert vm.num_instances <= 2 * len(scene[0])


def test_boxes_sequence_matches_reference() -> None:
    rng = np.random.default_rng(7)
    vm = VoxelMap(feature_dim=D, instance_alpha=2.0, instance_distance_eps=0.05, instance_min_points=5)
    ref = RetrievalReference(D, alpha=2.0, distance_eps=0.05, min_points=5)
    scene = _scene(rng, objects=20)
    for frame in range(6):
        f, conf, offsets, pts = _frame(rng, scene, 5)
        c, lo, hi, n = candidate_boxes(offsets, pts)
        ids, merged = vm.observe_instance_boxes(f, conf, c, lo, hi, n, frame * 3)
        rids, rmerged = ref.observe_boxes(f, conf, c, lo, hi, n, frame * 3)
        np.testing.assert_array_equal(ids, rids)
        np.testing.assert_array_equal(merged, rmerged)
    _assert_same_table(vm, ref)
    assert ref.last_frame.max() == 15


def test_points_and_boxes_paths_agree() -> None:
    rng = np.random.default_rng(3)
    a = VoxelMap(feature_dim=D)
    b = VoxelMap(feature_dim=D)
    scene = _scene(rng)
    for frame in range(4):
        f, conf, offsets, pts = _frame(rng, scene, 20)
        c, lo, hi, n = candidate_boxes(offsets, pts)
        ra = a.observe_instances(f, conf, offsets, pts, frame)
        rb = b.observe_instance_boxes(f, conf, c, lo, hi, n, frame)
        np.testing.assert_array_equal(ra[0], rb[0])
    ia, ib = a.instances(), b.instances()
    for key in ia:
        np.testing.assert_allclose(ia[key], ib[key], atol=1e-5, err_msg=key)


def test_candidate_boxes_reference_is_percentiles() -> None:
    rng = np.random.default_rng(5)
    counts = np.array([1, 0, 7, 100])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    pts = rng.normal(size=(counts.sum(), 3)).astype(np.float32)
    c, lo, hi, n = candidate_boxes(offsets, pts)
    np.testing.assert_array_equal(n, counts)
    for j in (0, 2, 3):
        p = pts[offsets[j] : offsets[j + 1]].astype(np.float64)
        np.testing.assert_allclose(c[j], p.mean(axis=0), atol=1e-6)
        np.testing.assert_allclose(lo[j], np.quantile(p, 0.02, axis=0), atol=1e-6)
        np.testing.assert_allclose(hi[j], np.quantile(p, 0.98, axis=0), atol=1e-6)


def test_query_matches_reference_with_ties_and_padding() -> None:
    rng = np.random.default_rng(11)
    vm = VoxelMap(feature_dim=D, instance_min_points=1)
    ref = RetrievalReference(D, min_points=1)
    base = _unit(rng.normal(size=(6, D)))
    pick = rng.integers(0, 6, size=25)  # repeated features -> exactly tied scores
    f = base[pick]
    c = (np.arange(25, dtype=np.float32)[:, None] * np.array([[5.0, 0, 0]], np.float32)).astype(np.float32)
    n = np.full(25, 10, np.int64)
    lo, hi = c - 0.1, c + 0.2
    conf = np.ones(25, np.float32)
    vm.observe_instance_boxes(f, conf, c, lo, hi, n, 0)
    ref.observe_boxes(f, conf, c, lo, hi, n, 0)
    assert vm.num_instances == 25
    text = rng.normal(size=(4, D)).astype(np.float32)
    text[0] = base[2] * 3.0
    negatives = rng.normal(size=(3, D)).astype(np.float32) * 2.0  # not unit: the core normalises
    for k in (1, 5, 25, 40):
        for neg in (None, negatives):
            got = vm.query_instances(text, k, neg)
            want = ref.query(text, k, neg)
            assert got[0].shape == (4, k) and got[2].shape == (4, k, 3) and got[5].shape == (4, k)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_allclose(got[1], want[1], atol=1e-5)
            for g, w in zip(got[2:5], want[2:5], strict=True):
                np.testing.assert_allclose(g, w, atol=1e-6)
            np.testing.assert_allclose(got[5], want[5], atol=1e-5)  # NaN where padded or without negatives
            filled = got[5][:, : min(k, 25)]
            assert np.isnan(filled).all() if neg is None else not np.isnan(filled).any()
    ids, scores, cen, _, _, rel = vm.query_instances(text, 40, negatives)
    assert (ids[:, 25:] == -1).all() and np.isneginf(scores[:, 25:]).all() and np.isnan(cen[:, 25:]).all()
    assert np.isnan(rel[:, 25:]).all() and ((rel[:, :25] > 0) & (rel[:, :25] < 1)).all()
    assert np.all(np.diff(scores[:, :25], axis=1) <= 0)
    # the exact copies of base[2] come first, with cosine 1, ascending ids
    expect = np.flatnonzero(pick == 2)
    np.testing.assert_array_equal(ids[0, : len(expect)], expect)
    np.testing.assert_allclose(scores[0, : len(expect)], 1.0, atol=1e-6)


def test_empty_map_query_is_padding() -> None:
    vm = VoxelMap(feature_dim=D)
    ids, scores, cen, lo, hi, rel = vm.query_instances(np.ones((2, D), np.float32), 3, np.ones((1, D), np.float32))
    assert (ids == -1).all() and np.isneginf(scores).all() and np.isnan(lo).all() and np.isnan(hi).all()
    assert np.isnan(cen).all() and np.isnan(rel).all()
    inst = vm.instances()
    assert inst["features"].shape == (0, D) and inst["ids"].shape == (0,)


def _good(m: int = 2, n_per: int = 30):
    rng = np.random.default_rng(0)
    f = _unit(rng.normal(size=(m, D)))
    conf = np.ones(m, np.float32)
    offsets = np.arange(m + 1, dtype=np.int64) * n_per
    pts = rng.normal(size=(m * n_per, 3)).astype(np.float32)
    return f, conf, offsets, pts


@pytest.mark.parametrize(
    ("arg", "bad", "exc", "needle"),
    [
        ("f", np.zeros((2, D + 1), np.float32), ValueError, "mask_features"),
        ("f", np.zeros((2, D), np.float64), TypeError, "mask_features"),
        ("f", np.zeros((2, D), np.float32), ValueError, "mask_features"),  # zero rows
        ("f", np.full((2, D), np.nan, np.float32), ValueError, "mask_features"),
        ("conf", np.ones(3, np.float32), ValueError, "mask_confidence"),
        ("conf", np.array([1.0, -0.5], np.float32), ValueError, "mask_confidence"),
        ("conf", np.array([1.0, np.inf], np.float32), ValueError, "mask_confidence"),
        ("offsets", np.array([0, 30], np.int64), ValueError, "point_offsets"),
        ("offsets", np.array([0, 40, 30], np.int64), ValueError, "point_offsets"),
        ("offsets", np.array([0, 30, 59], np.int64), ValueError, "point_offsets"),
        ("offsets", np.array([-1, 30, 60], np.int64), ValueError, "point_offsets"),
        ("offsets", np.array([5, 30, 60], np.int64), ValueError, "point_offsets"),
        ("offsets", np.array([0, 30, 60], np.int32), TypeError, "point_offsets"),
        ("pts", np.zeros((60, 2), np.float32), ValueError, "points"),
        ("pts", np.full((60, 3), np.inf, np.float32), ValueError, "points"),
        ("pts", "not an array", TypeError, "points"),
    ],
)
def test_observe_instances_bad_inputs(arg: str, bad, exc, needle: str) -> None:
    vm = VoxelMap(feature_dim=D)
    args = dict(zip(("f", "conf", "offsets", "pts"), _good(), strict=True))
    args[arg] = bad
    with pytest.raises(exc, match=needle):
        vm.observe_instances(args["f"], args["conf"], args["offsets"], args["pts"], 0)
    assert vm.num_instances == 0


def test_observe_instances_bad_frame_and_layout() -> None:
    vm = VoxelMap(feature_dim=D)
    f, conf, offsets, pts = _good()
    with pytest.raises(ValueError, match="frame_index"):
        vm.observe_instances(f, conf, offsets, pts, -1)
    with pytest.raises(ValueError, match="points"):
        vm.observe_instances(f, conf, offsets, np.asfortranarray(pts), 0)
    ids, merged = vm.observe_instances(f, conf, offsets, pts, 0)
    assert (ids >= 0).all()


@pytest.mark.parametrize(
    ("arg", "bad", "exc", "needle"),
    [
        ("c", np.zeros((3, 3), np.float32), ValueError, "centroids"),
        ("c", np.full((2, 3), np.nan, np.float32), ValueError, "centroids"),
        ("lo", np.ones((2, 3), np.float32) * 5, ValueError, "extents_min"),
        ("hi", np.zeros((2, 4), np.float32), ValueError, "extents_max"),
        ("n", np.array([10, -1], np.int64), ValueError, "point_counts"),
        ("n", np.array([10], np.int64), ValueError, "point_counts"),
        ("n", np.array([10, 10], np.float32), TypeError, "point_counts"),
    ],
)
def test_observe_instance_boxes_bad_inputs(arg: str, bad, exc, needle: str) -> None:
    vm = VoxelMap(feature_dim=D)
    f, conf, _, _ = _good()
    args = {
        "c": np.zeros((2, 3), np.float32),
        "lo": -np.ones((2, 3), np.float32),
        "hi": np.ones((2, 3), np.float32),
        "n": np.array([30, 30], np.int64),
    }
    args[arg] = bad
    with pytest.raises(exc, match=needle):
        vm.observe_instance_boxes(f, conf, args["c"], args["lo"], args["hi"], args["n"], 0)
    assert vm.num_instances == 0


def test_query_bad_inputs() -> None:
    vm = VoxelMap(feature_dim=D)
    with pytest.raises(ValueError, match="text_features"):
        vm.query_instances(np.ones((2, D - 1), np.float32), 3)
    with pytest.raises(ValueError, match="text_features"):
        vm.query_instances(np.zeros((1, D), np.float32), 3)
    with pytest.raises(TypeError, match="text_features"):
        vm.query_instances(np.ones((1, D), np.float64), 3)
    with pytest.raises(ValueError, match="text_features"):
        vm.query_instances(np.full((1, D), np.nan, np.float32), 3)
    with pytest.raises(ValueError, match="top_k"):
        vm.query_instances(np.ones((1, D), np.float32), 0)


def test_instances_survive_save_and_load() -> None:
    rng = np.random.default_rng(4)
    vm = VoxelMap(feature_dim=D)
    scene = _scene(rng)
    for frame in range(3):
        vm.observe_instances(*_frame(rng, scene, 20), frame)
    assert vm.num_instances > 0
    back = VoxelMap.from_bytes(vm.to_bytes())
    a, b = vm.instances(), back.instances()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # the loaded map keeps merging exactly like the original
    f, conf, offsets, pts = _frame(rng, scene, 20)
    np.testing.assert_array_equal(
        vm.observe_instances(f, conf, offsets, pts, 3)[0], back.observe_instances(f, conf, offsets, pts, 3)[0]
    )


def test_query_instances_in_one_call_matches_the_previous_path() -> None:
    """``semantic.queries.query_instances`` (one core call, relevancy in the core) gives the hits of the path it
    replaced (core top-k, the whole table copied to numpy, relevancy in numpy)."""
    from o2vmap.bench.core import query_instances_before
    from o2vmap.semantic.queries import query_instances

    rng = np.random.default_rng(17)
    vm = VoxelMap(feature_dim=D)
    scene = _scene(rng, objects=40)
    for frame in range(4):
        vm.observe_instances(*_frame(rng, scene, 20), frame)
    negatives = rng.normal(size=(4, D)).astype(np.float32)
    for j in range(5):
        text = scene[0][j] + rng.normal(0, 0.2, D).astype(np.float32)
        for k in (1, 3, 100):
            new, old = query_instances(vm, text, negatives, k), query_instances_before(vm, text, negatives, k)
            assert [h.id for h in new] == [h.id for h in old] and len(new) == min(k, vm.num_instances)
            np.testing.assert_allclose([h.score for h in new], [h.score for h in old], atol=1e-6)
            np.testing.assert_allclose([h.relevancy for h in new], [h.relevancy for h in old], atol=1e-5)
            for a, b in zip(new, old, strict=True):
                np.testing.assert_array_equal(a.centroid, b.centroid)
                np.testing.assert_array_equal(a.extent_min, b.extent_min)
    assert query_instances(VoxelMap(feature_dim=D), scene[0][0], negatives, 3) == []
