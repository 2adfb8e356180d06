from __future__ import annotations

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import CornerTables, FieldConfig, NeuralField, TableConfig


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    _core.set_num_threads(1)


def test_growth_keeps_rows_and_adam_state():
    tables = CornerTables(TableConfig(feature_dim=4, initial_capacity=8), seed=3)
    opt = torch.optim.Adam(tables.parameters(), lr=0.1)
    ids = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7]])
    w = torch.full((1, 8), 0.125)
    for _ in range(3):
        geo, col = tables.interpolate(ids, w)
        opt.zero_grad()
        (geo.sum() + (col**2).sum()).backward()
        opt.step()
    old_geo = tables.geometry.detach().clone()
    old_col = tables.color.detach().clone()
    old_state = {
        k: {n: v.clone() if torch.is_tensor(v) else v for n, v in opt.state[p].items()}
        for k, p in (("g", tables.geometry), ("c", tables.color))
    }
    assert tables.grow(20, opt)
    assert tables.capacity == 32  # 8 -> 16 -> 32
    assert not tables.grow(32, opt)
    torch.testing.assert_close(tables.geometry[:8].detach(), old_geo)
    torch.testing.assert_close(tables.color[:8].detach(), old_col)
    for key, p in (("g", tables.geometry), ("c", tables.color)):
        st = opt.state[p]
        for name in ("exp_avg", "exp_avg_sq"):
            assert st[name].shape == (32, 4)
            torch.testing.assert_close(st[name][:8], old_state[key][name])
            assert torch.all(st[name][8:] == 0)
        torch.testing.assert_close(st["step"], old_state[key]["step"])
    # the optimizer now steps the new parameters
    assert opt.param_groups[0]["params"][0] is tables.geometry
    geo, _ = tables.interpolate(torch.tensor([[20] * 8]), w)
    opt.zero_grad()
    geo.sum().backward()
    before = tables.geometry.detach().clone()
    opt.step()
    assert not torch.equal(before[20], tables.geometry.detach()[20])


def test_new_rows_have_fixed_init_independent_of_growth_path():
    a = CornerTables(TableConfig(feature_dim=3, initial_capacity=4), seed=1)
    a.grow(5)
    a.grow(9)
    b = CornerTables(TableConfig(feature_dim=3, initial_capacity=4), seed=1)
    b.grow(16)
    torch.testing.assert_close(a.geometry.detach(), b.geometry.detach())


def test_interpolate_matches_manual_trilinear_and_checks_capacity():
    tables = CornerTables(TableConfig(feature_dim=2, initial_capacity=16))
    ids = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7], [-1] * 8])
    w = torch.tensor([[0.5, 0.5, 0, 0, 0, 0, 0, 0], [0.0] * 8])
    geo, _ = tables.interpolate(ids, w)
    torch.testing.assert_close(geo[0], 0.5 * (tables.geometry[0] + tables.geometry[1]).detach())
    torch.testing.assert_close(geo[1], torch.zeros(2))
    with pytest.raises(ValueError, match="corner_ids"):
        tables.interpolate(torch.full((1, 8), 99), torch.ones(1, 8))


def test_bad_table_config():
    with pytest.raises(ValueError, match="feature_dim"):
        CornerTables(TableConfig(feature_dim=0))


def test_field_grows_with_map_and_is_deterministic():
    def make():
        vm = _core.VoxelMap(voxel_size=0.1)
        cfg = FieldConfig()
        cfg.tables.initial_capacity = 8
        f = NeuralField(vm, cfg)
        pts = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 3)).astype(np.float32)
        vm.allocate_points(pts)
        occ, col = f(torch.from_numpy(pts))
        return f, occ, col

    f1, o1, c1 = make()
    _, o2, c2 = make()
    assert f1.tables.capacity >= f1.voxel_map.num_corners
    torch.testing.assert_close(o1, o2)
    torch.testing.assert_close(c1, c2)
    assert bool(((o1 >= 0) & (o1 <= 1)).all()) and bool(((c1 >= 0) & (c1 <= 1)).all())
    occ, _ = f1(torch.tensor([[5.0, 5.0, 5.0]]))
    assert float(occ[0]) == 0.0
    with pytest.raises(ValueError, match="points"):
        f1(torch.zeros(3, 2))
