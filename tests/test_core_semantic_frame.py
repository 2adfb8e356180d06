"""One core call per semantic frame (``VoxelMap.integrate_semantic_frame`` via ``integrate_observation``) against the
two-step path it replaced: the same map state and the same instance table, on random frames and a real one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.bench.core import integrate_observation_two_step
from o2vmap.perception.masks import MaskSet, to_label_maps
from o2vmap.reference.fusion import mask_points
from o2vmap.semantic.integrate import SemanticObservation, integrate_observation, mask_pixel_csr

D = 16
CFG = dict(feature_dim=D, num_scales=3, queue_capacity=3, split_min_pixels=3, instance_min_points=15)


def _rigid(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    pose = np.eye(4)
    pose[:3, :3] = q
    pose[:3, 3] = rng.uniform(-1, 1, 3)
    return pose


def _masks(rng: np.random.Generator, h: int, w: int, count: int) -> np.ndarray:
    """Overlapping ellipses and rectangles: some pixels lie in more masks than there are scales."""
    v, u = np.mgrid[0:h, 0:w]
    out = np.zeros((count, h, w), bool)
    for j in range(count):
        cu, cv = rng.uniform(0, w), rng.uniform(0, h)
        ru, rv = rng.uniform(3, w / 2), rng.uniform(3, h / 2)
        if j % 2:
            out[j] = ((u - cu) / ru) ** 2 + ((v - cv) / rv) ** 2 < 1
        else:
            out[j] = (abs(u - cu) < ru) & (abs(v - cv) < rv)
    out[-1] = False  # an empty mask
    return out


def _observation(rng: np.random.Generator, masks: np.ndarray, base: np.ndarray) -> SemanticObservation:
    count = len(masks)
    features = base[:count] + rng.normal(0, 0.1, (count, D))
    scores = rng.uniform(0.1, 1.0, count).astype(np.float32)
    confidence = rng.uniform(0.3, 1.0, count).astype(np.float32)
    return SemanticObservation(MaskSet.from_masks(masks, scores), features.astype(np.float32), confidence)


def _random_frames(seed: int, frames: int = 3, h: int = 48, w: int = 64):
    rng = np.random.default_rng(seed)
    K = np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
    pose0 = _rigid(rng)
    base = rng.normal(size=(12, D))
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(frames):
        depth = (1.0 + 0.01 * xx + 0.005 * yy + rng.normal(0, 0.02, (h, w))).astype(np.float32)
        depth[rng.random((h, w)) < 0.05] = 0.0
        depth[rng.random((h, w)) < 0.02] = np.nan
        depth[rng.random((h, w)) < 0.02] = 20.0  # beyond depth_max
        pose = pose0.copy()
        pose[:3, 3] += rng.normal(0, 0.02, 3)  # the same view: instances merge across frames
        yield depth, K, pose, _observation(rng, _masks(rng, h, w, 12), base), i


def _same_table(a: VoxelMap, b: VoxelMap, exact: bool) -> None:
    ta, tb = a.instances(), b.instances()
    assert ta.keys() == tb.keys()
    for key in ta:
        if exact or ta[key].dtype != np.float32:
            np.testing.assert_array_equal(ta[key], tb[key], err_msg=key)
        else:
            np.testing.assert_allclose(ta[key], tb[key], rtol=1e-6, atol=2e-6, err_msg=key)


def _same_voxels(a: VoxelMap, b: VoxelMap) -> None:
    np.testing.assert_array_equal(a.base_voxels()[0], b.base_voxels()[0])
    np.testing.assert_array_equal(a.leaf_ids(), b.leaf_ids())
    ids, fa, oa = a.fused_features()
    _, fb, ob = b.fused_features()
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(fa, fb)


def _integrate_exact_two_step(vm: VoxelMap, depth, K, pose, obs: SemanticObservation, frame: int, stride: int):
    """integrate_frame, then observe_instances with the points the one-call path defines (reference, f32 exact)."""
    cfg = vm.config
    labels = to_label_maps(obs.masks, num_scales=cfg["num_scales"], min_area=0)
    K32, T32 = np.float32(K), np.float32(pose)
    stats = vm.integrate_frame(depth, K32, T32, labels, obs.features, obs.confidence, frame)
    offsets, points = mask_points(
        obs.masks.masks, depth, K32, T32, stride, cfg["voxel_size"], cfg["depth_min"], cfg["depth_max"]
    )
    ids, merged = vm.observe_instances(obs.features, obs.confidence, offsets, points, frame)
    return stats, ids, merged


@pytest.mark.parametrize(("seed", "stride"), [(0, 1), (1, 2), (2, 3)])
def test_one_call_is_the_two_step_path_bit_for_bit(seed: int, stride: int) -> None:
    one, two = VoxelMap(**CFG), VoxelMap(**CFG)
    merged_any = False
    for depth, K, pose, obs, i in _random_frames(seed):
        stats, ids = integrate_observation(one, depth, K, pose, obs, i, point_stride=stride)
        want_stats, want_ids, want_merged = _integrate_exact_two_step(two, depth, K, pose, obs, i, stride)
        np.testing.assert_array_equal(ids, want_ids)
        for key, value in want_stats.items():
            assert stats[key] == value, key
        assert stats["instances_merged"] == int(want_merged.sum())
        assert stats["instances_new"] == int(((want_ids >= 0) & ~want_merged).sum())
        assert stats["masks"] == len(obs.masks)
        merged_any |= bool(want_merged.any())
        assert one.to_bytes() == two.to_bytes()  # the whole map: octree, queues, instances
    assert merged_any and one.num_instances > 0 and (ids == -1).any()  # merges, creations, skips all happen


@pytest.mark.parametrize("seed", [3, 4])
def test_one_call_matches_the_previous_float64_path(seed: int) -> None:
    """Against the path before this change (numpy float64 back-projection): same voxels, ids, and instance table
    up to the float32 rounding of the points."""
    one, old = VoxelMap(**CFG), VoxelMap(**CFG)
    for depth, K, pose, obs, i in _random_frames(seed):
        stats, ids = integrate_observation(one, depth, K, pose, obs, i, point_stride=2)
        old_stats, old_ids = integrate_observation_two_step(old, depth, K, pose, obs, i, point_stride=2)
        np.testing.assert_array_equal(ids, old_ids)
        assert {k: stats[k] for k in old_stats} == old_stats
    _same_voxels(one, old)
    _same_table(one, old, exact=False)


def test_real_frame_matches_both_paths(shared_data: Path) -> None:
    from o2vmap.datasets import load

    root = shared_data / "7scenes-kitchen"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    ds = load(root)
    rng = np.random.default_rng(7)
    base = rng.normal(size=(40, D))
    maps = [VoxelMap(**{**CFG, "instance_min_points": 20}) for _ in range(3)]
    for i in (0, 10):
        f = ds[i]
        h, w = f.depth.shape
        obs = _observation(rng, _masks(rng, h, w, 40), base)
        K = f.intrinsics.matrix()
        stats, ids = integrate_observation(maps[0], f.depth, K, f.pose, obs, i, point_stride=2)
        _, want_ids, _ = _integrate_exact_two_step(maps[1], f.depth, K, f.pose, obs, i, 2)
        _, old_ids = integrate_observation_two_step(maps[2], f.depth, K, f.pose, obs, i, point_stride=2)
        np.testing.assert_array_equal(ids, want_ids)
        np.testing.assert_array_equal(ids, old_ids)
        assert stats["rejected_nonpositive"] > 0.05 * h * w  # real holes (about 11% in frame 0)
    assert maps[0].to_bytes() == maps[1].to_bytes()
    assert maps[0].num_instances >= 20
    _same_voxels(maps[0], maps[2])
    _same_table(maps[0], maps[2], exact=False)


def test_mask_pixel_csr_is_the_strided_pixels_of_each_mask() -> None:
    rng = np.random.default_rng(5)
    masks = rng.random((4, 7, 9)) < 0.4
    offsets, pixels = mask_pixel_csr(masks, 2)
    assert offsets.dtype == np.int64 and pixels.dtype == np.int64
    for j in range(4):
        v, u = np.nonzero(masks[j])
        keep = (u % 2 == 0) & (v % 2 == 0)
        np.testing.assert_array_equal(pixels[offsets[j] : offsets[j + 1]], (v * 9 + u)[keep])
    with pytest.raises(ValueError, match="stride"):
        mask_pixel_csr(masks, 0)
    with pytest.raises(ValueError, match="masks"):
        mask_pixel_csr(masks[0], 1)


def _good_call() -> dict:
    depth, K, pose, obs, _ = next(_random_frames(9))
    labels = to_label_maps(obs.masks, num_scales=3, min_area=0)
    offsets, pixels = mask_pixel_csr(obs.masks.masks, 2)
    return dict(
        depth=depth,
        K=np.float32(K),
        T_wc=np.float32(pose),
        label_maps=labels,
        mask_features=obs.features,
        mask_confidence=obs.confidence,
        mask_pixel_offsets=offsets,
        mask_pixels=pixels,
        point_stride=2,
        frame_index=0,
    )


@pytest.mark.parametrize(
    ("arg", "bad", "exc", "needle"),
    [
        ("mask_pixel_offsets", lambda a: a[:-1], ValueError, "mask_pixel_offsets"),
        ("mask_pixel_offsets", lambda a: a[::-1].copy(), ValueError, "mask_pixel_offsets"),
        ("mask_pixel_offsets", lambda a: a - 1, ValueError, "mask_pixel_offsets"),
        ("mask_pixel_offsets", lambda a: a.astype(np.int32), TypeError, "mask_pixel_offsets"),
        ("mask_pixels", lambda a: a + 48 * 64, ValueError, "mask_pixels"),
        ("mask_pixels", lambda a: -a - 1, ValueError, "mask_pixels"),
        ("mask_pixels", lambda a: a[:-1], ValueError, "mask_pixel_offsets"),
        ("mask_pixels", lambda a: a.astype(np.float32), TypeError, "mask_pixels"),
        ("point_stride", lambda a: 0, ValueError, "point_stride"),
        ("point_stride", lambda a: -2, ValueError, "point_stride"),
        ("point_stride", lambda a: 1.5, TypeError, "point_stride"),
        ("frame_index", lambda a: -1, ValueError, "frame_index"),
        ("frame_index", lambda a: 2**40, ValueError, "frame_index"),
        ("mask_features", lambda a: np.full_like(a, np.nan), ValueError, "mask_features"),
        ("mask_confidence", lambda a: -a, ValueError, "mask_confidence"),
        ("T_wc", lambda a: a * 3, ValueError, "T_wc"),
        ("K", lambda a: np.ascontiguousarray(a.T), ValueError, "K"),
    ],
)
def test_bad_inputs_change_nothing(arg: str, bad, exc: type, needle: str) -> None:
    vm = VoxelMap(**CFG)
    good = _good_call()
    vm.integrate_semantic_frame(**good)
    before = vm.to_bytes()
    args = {**good, arg: bad(good[arg])}
    with pytest.raises(exc, match=needle):
        vm.integrate_semantic_frame(**args)
    assert vm.to_bytes() == before
