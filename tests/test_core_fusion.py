"""Frame integration, splitting and voting of ``o2vmap._core.VoxelMap`` against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.reference.fusion import ReferenceMap, backproject

H, W, M, D, S = 48, 64, 10, 16, 3


def rigid(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    t = np.eye(4, dtype=np.float32)
    t[:3, :3] = q
    t[:3, 3] = rng.uniform(-1, 1, 3)
    return t


def intrinsics() -> np.ndarray:
    return np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]], np.float32)


def labels(rng: np.random.Generator, m: int = M) -> np.ndarray:
    out = np.empty((S, H, W), np.int32)
    for s, cell in enumerate([6, 12, 24]):
        grid = rng.integers(-1, m, size=(H // cell + 1, W // cell + 1))
        out[s] = np.kron(grid, np.ones((cell, cell), np.int64))[:H, :W]
    return out


def frame(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (1.0 + 0.01 * xx + 0.005 * yy + rng.normal(0, 0.02, (H, W))).astype(np.float32)
    return depth, intrinsics(), rigid(rng), labels(rng)


def masks(rng: np.random.Generator, m: int = M) -> tuple[np.ndarray, np.ndarray]:
    feats = rng.normal(size=(m, D)).astype(np.float32)
    conf = rng.uniform(0.2, 1.0, m).astype(np.float32)
    return feats, conf


CFG = dict(
    voxel_size=0.16,
    feature_dim=D,
    num_scales=S,
    queue_capacity=3,
    merge_threshold=0.85,
    split_min_pixels=3,
    depth_min=0.05,
    depth_max=12.0,
)


def pair(**kw: object) -> tuple[VoxelMap, ReferenceMap]:
    cfg = {**CFG, **kw}
    return VoxelMap(feature_precision="f32", **cfg), ReferenceMap(**cfg)  # type: ignore[arg-type]


def assert_same_map(vm: VoxelMap, ref: ReferenceMap, atol: float = 1e-4) -> None:
    keys, _, _ = vm.base_voxels()
    np.testing.assert_array_equal(keys, ref.base_keys)
    _, _, depths, _, is_leaf = vm.nodes()
    np.testing.assert_array_equal(depths, ref.node_depth)
    np.testing.assert_array_equal(is_leaf, ref.node_first_child < 0)
    ids, feats, obs = vm.fused_features()
    rids, rfeats, robs = ref.fused_features()
    np.testing.assert_array_equal(ids, rids)
    np.testing.assert_array_equal(obs, robs)
    np.testing.assert_allclose(feats, rfeats, atol=atol)
    # queue contents of a few observed leaves
    for leaf in ids[obs.any(axis=1)][:20]:
        for s in range(S):
            f, w, seen = vm.queue(int(leaf), s)
            b = ref.slot[leaf * S + s]
            n = 0 if b < 0 else ref.lens[b]
            assert len(w) == n
            if n:
                np.testing.assert_allclose(w, ref.weights[b, :n], rtol=1e-5)
                np.testing.assert_array_equal(seen, ref.last_seen[b, :n])
                np.testing.assert_allclose(f, ref.rows[b, :n], atol=atol)


@pytest.mark.parametrize("split", [False, True])
def test_integrate_frame_matches_reference(split: bool) -> None:
    rng = np.random.default_rng(1 + split)
    vm, ref = pair(split_threshold=0.75 if split else -1.0)
    feats, conf = masks(rng)
    splits = 0
    _, _, t0, _ = frame(rng)
    for i in range(3):
        depth, K, T, lab = frame(rng)
        T = t0.copy()  # the same view each time (with new depth noise and labels): queues see every frame
        T[:3, 3] += rng.normal(0, 0.01, 3)
        # features drift a little between frames so that some votes merge and others open entries
        f = feats + rng.normal(0, 0.05, feats.shape).astype(np.float32)
        got = vm.integrate_frame(depth, K, T, lab, f, conf, i)
        want = ref.integrate_frame(depth, K, T, lab, f, conf, i)
        assert got == want
        assert got["pixels_used"] == H * W
        splits += got["splits"]
    assert (splits > 0) == split
    if not split:
        assert vm.num_nodes == vm.num_base_voxels
    else:
        assert vm.num_nodes > vm.num_base_voxels
    assert_same_map(vm, ref)
    used = np.arange(ref.queue_capacity)[None] < ref.lens[:, None]
    norms = np.linalg.norm(ref.rows, axis=2)[used]
    assert (norms < 0.999).any()  # some votes merged
    assert (ref.lens == ref.queue_capacity).any()  # some queues are full (evictions)
    assert len(np.unique(ref.last_seen[used])) == 3


def test_split_two_levels_matches_reference() -> None:
    rng = np.random.default_rng(7)
    vm, ref = pair(max_depth=2, voxel_size=0.32, split_threshold=0.75)
    depth, K, T, lab = frame(rng)
    feats, conf = masks(rng)
    got = vm.integrate_frame(depth, K, T, lab, feats, conf, 0)
    assert got == ref.integrate_frame(depth, K, T, lab, feats, conf, 0)
    _, _, depths, _, _ = vm.nodes()
    assert depths.max() == 2
    assert_same_map(vm, ref)


def test_integrate_points_matches_reference_and_counts() -> None:
    rng = np.random.default_rng(3)
    n = 4000
    pts = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    pts[:7] = np.nan
    pts[7:10, 1] = np.inf
    pts[10:13] = 1e9  # beyond the grid range
    lab = rng.integers(-1, M, (S, n)).astype(np.int32)
    lab[:, 20:50] = -1
    feats, conf = masks(rng)
    conf[0] = 0.0  # zero-confidence mask: its pairs cast no vote
    vm, ref = pair(split_threshold=0.3)
    got = vm.integrate_points(pts, lab, feats, conf, 5)
    assert got == ref.integrate_points(pts, lab, feats, conf, 5)
    assert got["rejected_invalid"] == 10
    assert got["rejected_out_of_range"] == 3
    assert got["rejected_unlabeled"] >= 30
    assert got["pixels_used"] == n - 13
    assert got["votes"] < got["pairs"]
    assert_same_map(vm, ref)


def test_rejected_pixels_are_counted() -> None:
    rng = np.random.default_rng(4)
    depth, K, T, lab = frame(rng)
    depth[0, :5] = np.nan
    depth[1, :3] = np.inf
    depth[2, :4] = 0.0
    depth[3, :2] = -1.0
    depth[4, :6] = 20.0
    depth[5, :1] = 0.01
    feats, conf = masks(rng)
    vm = VoxelMap(**CFG, split_threshold=-1.0)
    s = vm.integrate_frame(depth, K, T, lab, feats, conf, 0)
    assert s["rejected_invalid"] == 8
    assert s["rejected_nonpositive"] == 6
    assert s["rejected_out_of_range"] == 7
    assert s["pixels_used"] == H * W - 21
    assert s["pixels_total"] == H * W
    pts, pixel, counts = backproject(depth, K, T, 0.05, 12.0)
    assert len(pts) == s["pixels_used"]
    assert counts["rejected_out_of_range"] == 7


def test_all_zero_depth_integrates_nothing() -> None:
    rng = np.random.default_rng(5)
    _, K, T, lab = frame(rng)
    feats, conf = masks(rng)
    vm = VoxelMap(**CFG)
    s = vm.integrate_frame(np.zeros((H, W), np.float32), K, T, lab, feats, conf, 0)
    assert s["pixels_used"] == 0 and s["votes"] == 0 and s["voxels_allocated"] == 0
    assert s["rejected_nonpositive"] == H * W
    ids, f, obs = vm.fused_features()
    assert ids.shape == (0,) and f.shape == (0, S, D) and obs.shape == (0, S)


def test_no_masks_only_allocates() -> None:
    rng = np.random.default_rng(6)
    depth, K, T, _ = frame(rng)
    vm = VoxelMap(**CFG)
    lab = np.full((S, H, W), -1, np.int32)
    s = vm.integrate_frame(depth, K, T, lab, np.zeros((0, D), np.float32), np.zeros(0, np.float32), 0)
    assert s["rejected_unlabeled"] == H * W and s["votes"] == 0 and s["voxels_allocated"] > 0


def test_f16_storage_close_to_f32_reference() -> None:
    rng = np.random.default_rng(8)
    cfg = {**CFG, "split_threshold": 0.75}
    vm = VoxelMap(feature_precision="f16", **cfg)  # type: ignore[arg-type]
    ref = ReferenceMap(**cfg)  # type: ignore[arg-type]
    depth, K, T, lab = frame(rng)
    feats, conf = masks(rng)
    assert vm.integrate_frame(depth, K, T, lab, feats, conf, 0) == ref.integrate_frame(depth, K, T, lab, feats, conf, 0)
    _, f, obs = vm.fused_features()
    _, rf, robs = ref.fused_features()
    np.testing.assert_array_equal(obs, robs)
    np.testing.assert_allclose(f, rf, atol=3e-3)


def test_fused_features_single_scale_and_queue_errors() -> None:
    rng = np.random.default_rng(9)
    vm = VoxelMap(**CFG)
    depth, K, T, lab = frame(rng)
    feats, conf = masks(rng)
    vm.integrate_frame(depth, K, T, lab, feats, conf, 0)
    ids, f_all, o_all = vm.fused_features()
    ids1, f1, o1 = vm.fused_features(1)
    np.testing.assert_array_equal(ids, ids1)
    np.testing.assert_array_equal(f1, f_all[:, 1])
    np.testing.assert_array_equal(o1, o_all[:, 1])
    norms = np.linalg.norm(f_all[o_all], axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-3)
    with pytest.raises(ValueError, match="scale"):
        vm.fused_features(S)
    with pytest.raises(KeyError):
        vm.queue(10**6, 0)
    with pytest.raises(ValueError, match="scale"):
        vm.queue(int(ids[0]), S)
    f, w, seen = vm.queue(int(ids[0]), 0)
    assert f.dtype == np.float32 and w.dtype == np.float32 and seen.dtype == np.int64


def _good(rng: np.random.Generator) -> dict[str, object]:
    depth, K, T, lab = frame(rng)
    feats, conf = masks(rng)
    return dict(depth=depth, K=K, T_wc=T, label_maps=lab, mask_features=feats, mask_confidence=conf, frame_index=0)


def _nan_pose(a: dict) -> None:
    a["T_wc"][0, 1] = np.nan


def _scaled_pose(a: dict) -> None:
    a["T_wc"][:3, :3] *= 1.1


def _reflect_pose(a: dict) -> None:
    a["T_wc"][:3, 0] *= -1


def _bad_last_row(a: dict) -> None:
    a["T_wc"][3, 0] = 0.5


def _neg_fx(a: dict) -> None:
    a["K"][0, 0] = -5


def _skew(a: dict) -> None:
    a["K"][0, 1] = 0.3


def _transposed_k(a: dict) -> None:
    a["K"] = np.ascontiguousarray(a["K"].T)


def _label_too_big(a: dict) -> None:
    a["label_maps"][1, 3, 3] = M


def _label_below(a: dict) -> None:
    a["label_maps"][0, 0, 0] = -2


def _neg_conf(a: dict) -> None:
    a["mask_confidence"][2] = -0.1


def _nan_conf(a: dict) -> None:
    a["mask_confidence"][2] = np.nan


def _nan_feat(a: dict) -> None:
    a["mask_features"][1, 1] = np.nan


def _zero_feat(a: dict) -> None:
    a["mask_features"][1] = 0


@pytest.mark.parametrize(
    ("mutate", "name"),
    [
        (_nan_pose, "T_wc"),
        (_scaled_pose, "T_wc"),
        (_reflect_pose, "T_wc"),
        (_bad_last_row, "T_wc"),
        (_neg_fx, "K"),
        (_skew, "K"),
        (_transposed_k, "K"),
        (_label_too_big, "label_maps"),
        (_label_below, "label_maps"),
        (_neg_conf, "mask_confidence"),
        (_nan_conf, "mask_confidence"),
        (_nan_feat, "mask_features"),
        (_zero_feat, "mask_features"),
    ],
)
def test_bad_values_raise_value_error(mutate: object, name: str) -> None:
    rng = np.random.default_rng(10)
    a = _good(rng)
    mutate(a)  # type: ignore[operator]
    vm = VoxelMap(**CFG)
    with pytest.raises(ValueError, match=name):
        vm.integrate_frame(**a)  # type: ignore[arg-type]
    assert vm.num_base_voxels == 0  # nothing was modified


@pytest.mark.parametrize(
    ("name", "value", "exc"),
    [
        ("depth", lambda a: a.astype(np.float64), TypeError),
        ("depth", lambda a: a[None], ValueError),
        ("depth", lambda a: a[:, ::2], ValueError),
        ("K", lambda a: a.astype(np.float64), TypeError),
        ("K", lambda a: a[:2], ValueError),
        ("T_wc", lambda a: a[:3], ValueError),
        ("label_maps", lambda a: a.astype(np.int64), TypeError),
        ("label_maps", lambda a: a[:2], ValueError),
        ("label_maps", lambda a: a[:, :, :-1], ValueError),
        ("mask_features", lambda a: a[:, :-1], ValueError),
        ("mask_features", lambda a: a.tolist(), TypeError),
        ("mask_confidence", lambda a: a[:-1], ValueError),
    ],
)
def test_bad_arrays_raise(name: str, value: object, exc: type) -> None:
    rng = np.random.default_rng(11)
    a = _good(rng)
    a[name] = value(a[name])  # type: ignore[operator]
    vm = VoxelMap(**CFG)
    with pytest.raises(exc, match=name):
        vm.integrate_frame(**a)  # type: ignore[arg-type]


def test_integrate_points_bad_arrays() -> None:
    vm = VoxelMap(**CFG)
    feats = np.ones((2, D), np.float32)
    conf = np.ones(2, np.float32)
    pts = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match="label_maps"):
        vm.integrate_points(pts, np.zeros((S, 4), np.int32), feats, conf, 0)
    with pytest.raises(ValueError, match="points"):
        vm.integrate_points(np.zeros((5, 2), np.float32), np.zeros((S, 5), np.int32), feats, conf, 0)
    with pytest.raises(ValueError, match="label_maps"):
        vm.integrate_points(pts, np.full((S, 5), 2, np.int32), feats, conf, 0)
