from __future__ import annotations

import numpy as np

from o2vmap import _core
from o2vmap.field.sampling import sample_rays
from o2vmap.reference.field import sample_rays_reference


def _map() -> _core.VoxelMap:
    _core.set_num_threads(1)
    vm = _core.VoxelMap(voxel_size=0.2)
    # a wall of voxels covering z in [1.0, 1.4]
    g = np.arange(-1.0, 1.0, 0.1, dtype=np.float32)
    x, y = np.meshgrid(g, g)
    for z in (1.05, 1.25):
        vm.allocate_points(np.stack([x.ravel(), y.ravel(), np.full(x.size, z, np.float32)], 1))
    return vm


def test_sampling_contract():
    vm = _map()
    o = np.zeros((3, 3), np.float32)
    d = np.array([[0, 0, 1], [0.1, 0, 1], [5, 0, 1]], np.float32)  # last ray misses the wall
    t_max = np.full(3, 3.0, np.float32)
    depth = np.array([1.2, 0.0, np.nan], np.float32)
    t, valid = sample_rays(vm, o, d, t_max, depth, 8, 4, seed=3)
    assert t.shape == (3, 12) and valid.shape == (3, 12)
    assert valid[0].all() and valid[1, :8].all() and not valid[1, 8:].any() and not valid[2].any()
    for r in range(3):
        tv = t[r, valid[r]]
        assert np.all(np.diff(tv) >= 0)
        np.testing.assert_array_equal(t[r, ~valid[r]], 3.0)
        pts = o[r] + tv[:, None] * d[r]
        assert np.all(vm.base_of_points(pts.astype(np.float32)) >= 0)
    assert np.sum((t[0] >= 1.14) & (t[0] <= 1.26)) >= 4  # surface band around 1.2
    t2, _ = sample_rays(vm, o, d, t_max, depth, 8, 4, seed=3)
    np.testing.assert_array_equal(t, t2)


def test_core_sampling_matches_the_reference():
    vm = _map()
    o = np.zeros((64, 3), np.float32)
    d = np.stack([np.linspace(-0.3, 0.3, 64), np.zeros(64), np.ones(64)], 1).astype(np.float32)
    t_max = np.full(64, 3.0, np.float32)
    depth = np.full(64, 1.2, np.float32)
    tc, vc = sample_rays(vm, o, d, t_max, depth, 16, 4, jitter=False)
    tr, vr = sample_rays_reference(vm, o, d, t_max, depth, 16, 4, jitter=False)
    np.testing.assert_array_equal(vc, vr)
    np.testing.assert_allclose(tc[vc], tr[vr], atol=vm.voxel_size / 4 + 1e-4)
