"""VoxelMap.raycast / sample_rays against the numpy references in o2vmap.reference.raycast."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap._core import VoxelMap
from o2vmap.reference import raycast as ref

F32 = np.float32


def make_map(rng: np.random.Generator, voxel_size: float, n: int, span: int = 5) -> tuple[VoxelMap, np.ndarray]:
    m = VoxelMap(voxel_size=voxel_size)
    keys = rng.integers(-span, span, size=(n, 3))
    m.allocate_points(((keys + 0.5) * voxel_size).astype(F32))
    got_keys = m.base_voxels()[0]
    return m, got_keys


def random_rays(rng: np.random.Generator, r: int, s: float, span: int = 7):
    o = rng.uniform(-span, span, size=(r, 3)) * s
    snap = rng.random((r, 3)) < 0.25  # some origins exactly on grid planes
    o = np.where(snap, np.round(o / s) * s, o).astype(F32)
    d = rng.normal(size=(r, 3))
    d = np.where(rng.random((r, 3)) < 0.25, 0.0, d)  # axis-parallel rays
    d[np.all(d == 0, axis=1), 0] = 1.0
    d = (d * rng.uniform(0.2, 3.0, size=(r, 1))).astype(F32)
    t_max = rng.uniform(0, 25 * s, size=r).astype(F32)
    return o, d, t_max


@pytest.mark.parametrize("voxel_size", [0.16, 0.25, 1.0])
def test_raycast_matches_references(voxel_size: float) -> None:
    rng = np.random.default_rng(int(voxel_size * 100))
    m, keys = make_map(rng, voxel_size, 150)
    o, d, t_max = random_rays(rng, 700, voxel_size)
    offsets, ids, tn, tf = m.raycast(o, d, t_max)
    assert offsets.dtype == np.int64 and ids.dtype == np.int64
    assert tn.dtype == np.float32 and tf.dtype == np.float32
    assert offsets.shape == (701,) and ids.shape == tn.shape == tf.shape == (offsets[-1],)
    assert len(ids) > 150  # the case is not trivially empty
    b_off, b_ids, b_tn, b_tf = ref.raycast_bruteforce(keys, voxel_size, o, d, t_max)
    np.testing.assert_array_equal(offsets, b_off)
    np.testing.assert_array_equal(ids, b_ids)
    np.testing.assert_allclose(tn, b_tn, rtol=1e-6, atol=0)
    np.testing.assert_allclose(tf, b_tf, rtol=1e-6, atol=0)
    d_off, d_ids, d_tn, d_tf, steps = ref.raycast_dda(keys, voxel_size, o, d, t_max)
    np.testing.assert_array_equal(offsets, d_off)
    np.testing.assert_array_equal(ids, d_ids)
    np.testing.assert_array_equal(tn, d_tn)
    np.testing.assert_array_equal(tf, d_tf)
    assert steps >= len(ids)
    # invariants: inside [0, t_max], positive length, ordered per ray
    ray = np.repeat(np.arange(700), np.diff(offsets))
    assert np.all((tn >= 0) & (tn < tf) & (tf <= t_max[ray]))
    same = ray[1:] == ray[:-1]
    assert np.all(tf[:-1][same] <= tn[1:][same])


def test_raycast_room_box_matches_dda_reference() -> None:
    # surface voxels of a 6 x 6 x 3 m room, rays from inside in all directions
    s = 0.16
    g = np.stack(np.meshgrid(*(np.arange(n) for n in (38, 38, 19)), indexing="ij"), -1).reshape(-1, 3)
    shell = g[(g == 0).any(1) | (g == [37, 37, 18]).any(1)]
    m = VoxelMap(voxel_size=s)
    m.allocate_points(((shell + 0.5) * s).astype(F32))
    keys = m.base_voxels()[0]
    rng = np.random.default_rng(3)
    r = 3000
    o = rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.7], size=(r, 3)).astype(F32)
    d = rng.normal(size=(r, 3)).astype(F32)
    t_max = np.full(r, 12.0, F32)
    offsets, ids, tn, tf = m.raycast(o, d / np.linalg.norm(d, axis=1, keepdims=True), t_max)
    want = ref.raycast_dda(keys, s, o, d / np.linalg.norm(d, axis=1, keepdims=True), t_max)
    for got, exp in zip((offsets, ids, tn, tf), want[:4], strict=True):
        np.testing.assert_array_equal(got, exp)
    assert np.all(np.diff(offsets) >= 1)  # every ray from inside hits the shell


@pytest.mark.parametrize("jitter", [True, False])
def test_sample_rays_matches_reference(jitter: bool) -> None:
    rng = np.random.default_rng(11 + jitter)
    s = 0.16
    m, keys = make_map(rng, s, 200, span=4)
    r = 500
    o, d, t_max = random_rays(rng, r, s, span=6)
    depth = rng.uniform(0.1, 2.0, size=r).astype(F32)
    depth[::5] = np.nan
    depth[1::7] = 0.0
    depth[2::9] = -1.0
    k, j = 16, 5
    t, valid = m.sample_rays(o, d, t_max, depth, k, j, surface_band=0.1, seed=1234, jitter=jitter)
    assert t.shape == valid.shape == (r, k + j) and t.dtype == np.float32 and valid.dtype == np.bool_
    offsets, _, tn, tf = m.raycast(o, d, t_max)
    want_t, want_valid = ref.sample_rays(offsets, tn, tf, t_max, depth, k, j, 0.1, seed=1234, jitter=jitter)
    np.testing.assert_array_equal(valid, want_valid)
    np.testing.assert_allclose(t, want_t, rtol=1e-6, atol=1e-7)
    # rows: valid first and ascending, invalid at t_max; counts follow the rule
    n_valid = valid.sum(1)
    assert np.all(valid == (np.arange(k + j)[None] < n_valid[:, None]))
    assert np.all(np.where(valid[:, 1:], np.diff(t, axis=1) >= 0, True))
    assert np.all(np.where(valid, True, t == t_max[:, None]))
    has_d = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(n_valid, np.where(np.diff(offsets) > 0, k, 0) + np.where(has_d, j, 0))
    # determinism per seed, and a different seed changes the jittered samples
    t2, _ = m.sample_rays(o, d, t_max, depth, k, j, surface_band=0.1, seed=1234, jitter=jitter)
    np.testing.assert_array_equal(t, t2)
    t3, _ = m.sample_rays(o, d, t_max, depth, k, j, surface_band=0.1, seed=99, jitter=jitter)
    assert np.array_equal(t, t3) != jitter


def test_sample_rays_defaults_and_zero_samples() -> None:
    m = VoxelMap(voxel_size=1.0)
    m.allocate_points(np.array([[0.5, 0.5, 0.5], [2.5, 0.5, 0.5]], F32))
    o = np.array([[0.0, 0.5, 0.5]], F32)
    d = np.array([[1.0, 0.0, 0.0]], F32)
    t, valid = m.sample_rays(o, d, np.array([5.0], F32), np.array([2.0], F32), 4, 2, jitter=False)
    np.testing.assert_allclose(t[0], [0.25, 0.75, 1.95, 2.05, 2.25, 2.75], rtol=1e-6)
    assert valid.all()
    t, valid = m.sample_rays(o, d, np.array([5.0], F32), np.array([2.0], F32), 0, 0)
    assert t.shape == valid.shape == (1, 0)


def test_rays_missing_the_map() -> None:
    m = VoxelMap(voxel_size=0.5)
    m.allocate_points(np.array([[0.1, 0.1, 0.1]], F32))
    keys = m.base_voxels()[0]
    o = np.array([[5.0, 5.0, 5.0], [0.25, 0.25, -3.0]], F32)
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], F32)  # away from the voxel
    t_max = np.full(2, 10.0, F32)
    offsets, ids, _, _ = m.raycast(o, d, t_max)
    assert offsets.tolist() == [0, 0, 0] and ids.size == 0
    want = ref.raycast_dda(keys, 0.5, o, d, t_max)
    assert want[0].tolist() == [0, 0, 0] and want[1].size == 0 and want[4] == 0
    assert ref.raycast_bruteforce(keys, 0.5, o, d, t_max)[0].tolist() == [0, 0, 0]


def test_raycast_empty_map_and_no_rays() -> None:
    m = VoxelMap()
    o = np.zeros((3, 3), F32)
    d = np.tile(np.array([1, 0, 0], F32), (3, 1))
    offsets, ids, tn, tf = m.raycast(o, d, np.ones(3, F32))
    np.testing.assert_array_equal(offsets, [0, 0, 0, 0])
    assert ids.size == tn.size == tf.size == 0
    offsets, ids, _, _ = m.raycast(np.zeros((0, 3), F32), np.zeros((0, 3), F32), np.zeros(0, F32))
    assert offsets.tolist() == [0] and ids.size == 0


def test_bad_inputs_raise_naming_the_argument() -> None:
    m = VoxelMap()
    m.allocate_points(np.zeros((1, 3), F32))
    o = np.zeros((2, 3), F32)
    d = np.tile(np.array([0, 0, 1], F32), (2, 1))
    t = np.ones(2, F32)
    dep = np.ones(2, F32)
    with pytest.raises(TypeError, match="origins"):
        m.raycast(o.astype(np.float64), d, t)
    with pytest.raises(TypeError, match="t_max"):
        m.raycast(o, d, [1.0, 1.0])
    with pytest.raises(ValueError, match="directions"):
        m.raycast(o, d[:, :2].copy(), t)
    with pytest.raises(ValueError, match="directions"):
        m.raycast(o, d[:1], t)
    with pytest.raises(ValueError, match="t_max"):
        m.raycast(o, d, np.ones(3, F32))
    with pytest.raises(ValueError, match="directions"):
        m.raycast(o, np.zeros((2, 3), F32), t)
    with pytest.raises(ValueError, match="directions"):
        m.raycast(o, np.where(d == 1, np.inf, 0).astype(F32), t)
    with pytest.raises(ValueError, match="origins"):
        m.raycast(np.full((2, 3), np.nan, F32), d, t)
    with pytest.raises(ValueError, match="t_max"):
        m.raycast(o, d, np.array([1.0, np.inf], F32))
    with pytest.raises(ValueError, match="t_max"):
        m.raycast(o, d, np.array([1.0, -1.0], F32))
    with pytest.raises(ValueError, match="C-contiguous"):
        m.raycast(np.zeros((3, 2), F32).T, d, t)
    with pytest.raises(ValueError, match="depth"):
        m.sample_rays(o, d, t, np.ones(3, F32), 4, 2)
    with pytest.raises(TypeError, match="depth"):
        m.sample_rays(o, d, t, np.ones(2), 4, 2)
    with pytest.raises(ValueError, match="surface_band"):
        m.sample_rays(o, d, t, dep, 4, 2, surface_band=1.5)
    with pytest.raises(ValueError, match="directions"):
        m.sample_rays(o, np.zeros((2, 3), F32), t, dep, 4, 2)
    with pytest.raises(ValueError, match="n_stratified"):
        m.sample_rays(o, d, t, dep, 1 << 17, 2)
    with pytest.raises(ValueError, match="n_stratified"):  # was an OverflowError naming nothing
        m.sample_rays(o, d, t, dep, -1, 2)
    # NaN / zero / negative depth only drops the surface samples
    tt, valid = m.sample_rays(o, d, t, np.array([np.nan, -2.0], F32), 4, 2)
    assert valid[:, 4:].sum() == 0 and np.all(tt[:, 4:] == 1.0)
