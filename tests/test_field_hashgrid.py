"""The color hash grid: the core's corners, scatter and row Adam against their plain torch references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import hashgrid
from o2vmap.field import rows as rows_module
from o2vmap.field.config import ColorGridConfig, FieldConfig
from o2vmap.field.hashgrid import ColorHashGrid, grid_row_sum
from o2vmap.field.rows import RowAdam


def _points(n: int = 500, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=gen) * 4.0 - 2.0).to(torch.float32)


def test_core_corners_equal_the_torch_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    grid = ColorHashGrid(ColorGridConfig(levels=3, cell=0.08, table_size=2**10))
    pts = _points()
    fast = grid.lookup(pts)
    monkeypatch.setattr(hashgrid, "_core_hash", None)  # the torch path (other devices)
    ref = grid.lookup(pts)
    # the same table row at every (point, level, corner), the same weights; the torch rows come from
    # ColorHashGrid.corners, the plain per-corner formula
    assert torch.equal(fast.rows[fast.local], ref.rows[ref.local])
    assert torch.equal(ref.rows[ref.local], grid.corners(pts)[0])
    torch.testing.assert_close(fast.weights, ref.weights, atol=1e-6, rtol=0)
    assert torch.equal(fast.rows, torch.unique(fast.rows))  # distinct and ascending
    assert fast.local.shape == (500, 3, 8)
    # rows of level l live in [l T, (l + 1) T)
    levels = torch.arange(3)[None, :, None]
    assert bool(((fast.rows[fast.local] // 2**10) == levels).all())


def test_weights_are_trilinear_and_features_interpolate_linear_tables() -> None:
    # a table whose rows hold the corner's own coordinates makes the interpolated feature the point itself:
    # checks hashing, offsets and weights together, level by level (no collisions in a big table)
    cfg = ColorGridConfig(levels=2, cell=0.5, features=3, table_size=2**20)
    grid = ColorHashGrid(cfg)
    pts = _points(200, seed=3)
    corners = grid.lookup(pts)
    offsets = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.float64)
    table = torch.zeros(grid.table.shape[0], 3, dtype=torch.float64)
    for lvl, cell in enumerate(grid.cell_sizes):
        base = torch.floor(pts.to(torch.float64) / cell)
        coords = (base[:, None, :] + offsets) * cell  # (P, 8, 3)
        rows = corners.rows[corners.local[:, lvl]]  # (P, 8)
        table[rows.reshape(-1)] = coords.reshape(-1, 3)
        assert torch.allclose(corners.weights[:, lvl].sum(-1), torch.ones(200), atol=1e-5)
    out = grid_row_sum(table[corners.rows].to(torch.float32), corners.local, corners.weights)
    torch.testing.assert_close(out[:, :3], pts, atol=1e-4, rtol=0)
    torch.testing.assert_close(out[:, 3:], pts, atol=1e-4, rtol=0)


def test_grid_row_sum_gradient_equals_plain_autograd() -> None:
    grid = ColorHashGrid(ColorGridConfig(levels=2, cell=0.1, features=4, table_size=2**8))
    corners = grid.lookup(_points(300, seed=1))
    gen = torch.Generator().manual_seed(2)
    values = torch.randn(corners.rows.numel(), 4, generator=gen, requires_grad=True)
    target = torch.randn(300, 8, generator=gen)
    out = grid_row_sum(values, corners.local, corners.weights)
    (g_fast,) = torch.autograd.grad(((out - target) ** 2).sum(), [values])
    ref_values = values.detach().clone().requires_grad_(True)
    ref = (ref_values[corners.local] * corners.weights[..., None]).sum(2).reshape(300, 8)
    torch.testing.assert_close(out, ref)
    (g_ref,) = torch.autograd.grad(((ref - target) ** 2).sum(), [ref_values])
    torch.testing.assert_close(g_fast, g_ref, atol=1e-5, rtol=1e-5)


def test_torch_backward_path_equals_the_core_scatter(monkeypatch: pytest.MonkeyPatch) -> None:
    grid = ColorHashGrid(ColorGridConfig(levels=2, cell=0.1, table_size=2**8))
    corners = grid.lookup(_points(100, seed=4))
    values = torch.randn(corners.rows.numel(), 4, requires_grad=True)
    g = torch.randn(100, 8)
    (fast,) = torch.autograd.grad(grid_row_sum(values, corners.local, corners.weights), [values], g)
    monkeypatch.setattr(rows_module, "_core_scatter", None)  # the index_add path (other devices)
    (plain,) = torch.autograd.grad(grid_row_sum(values, corners.local, corners.weights), [values], g)
    torch.testing.assert_close(fast, plain, atol=1e-5, rtol=1e-5)


def test_row_adam_core_path_equals_the_torch_reference() -> None:
    gen = torch.Generator().manual_seed(5)
    a_fast, b_fast = torch.randn(50, 4, generator=gen), torch.randn(50, 2, generator=gen)
    a_ref, b_ref = a_fast.clone(), b_fast.clone()
    fast, ref = RowAdam(lr=0.03), RowAdam(lr=0.03, fast=False)
    for _ in range(6):
        rows = torch.randperm(50, generator=gen)[:17]
        ga, gb = torch.randn(17, 4, generator=gen), torch.randn(17, 2, generator=gen)
        fast.step([a_fast, b_fast], rows, [ga, gb])
        ref.step([a_ref, b_ref], rows, [ga, gb])
    torch.testing.assert_close(a_fast, a_ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(b_fast, b_ref, atol=1e-6, rtol=1e-5)
    assert torch.equal(fast.steps, ref.steps)
    torch.testing.assert_close(fast.exp_avg_sq[0], ref.exp_avg_sq[0])


def test_core_functions_name_bad_arguments() -> None:
    pts = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="table_size"):
        _core.hash_grid_corners(pts, [0.1], 1000)
    with pytest.raises(ValueError, match="cell_sizes"):
        _core.hash_grid_corners(pts, [], 1024)
    with pytest.raises(ValueError, match="cell_sizes"):
        _core.hash_grid_corners(pts, [-0.1], 1024)
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="points"):
        _core.hash_grid_corners(bad, [0.1], 1024)
    with pytest.raises(TypeError, match="points"):
        _core.hash_grid_corners(pts.astype(np.float64), [0.1], 1024)
    local = np.zeros((4, 1, 8), np.int64)
    w = np.ones((4, 1, 8), np.float32)
    with pytest.raises(ValueError, match="grad"):
        _core.scatter_weighted_rows(local, w, np.ones((4, 2, 3), np.float32), 1)
    with pytest.raises(ValueError, match="local"):
        _core.scatter_weighted_rows(local + 5, w, np.ones((4, 1, 3), np.float32), 2)
    table = np.zeros((3, 2), np.float32)
    state = [np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), np.zeros(3, np.int64)]
    with pytest.raises(ValueError, match="twice"):
        _core.row_adam_step(table, *state, np.array([1, 1]), np.ones((2, 2), np.float32), 0.1, 0.9, 0.99, 1e-8, True)
    with pytest.raises(ValueError, match="grads"):
        _core.row_adam_step(table, *state, np.array([1]), np.ones((1, 3), np.float32), 0.1, 0.9, 0.99, 1e-8, True)
    with pytest.raises(ValueError, match="table_size"):
        ColorHashGrid(ColorGridConfig(levels=1, table_size=1000))
    with pytest.raises(ValueError, match="levels"):
        ColorHashGrid(ColorGridConfig(levels=0))


def test_trainer_steps_only_the_grid_rows_it_touched() -> None:
    from o2vmap.field.trainer import FieldTrainer

    cfg = FieldConfig()
    cfg.color_grid.levels = 2
    cfg.color_grid.table_size = 2**12
    cfg.sampling.num_rays = 256
    vmap = _core.VoxelMap(voxel_size=0.16)
    trainer = FieldTrainer(vmap, cfg)
    h, w = 24, 32
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    depth = np.full((h, w), 1.5, np.float32)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = (200, 40, 40)
    rgb[:, w // 2 :] = (40, 40, 200)
    before = trainer.field.color_grid.table.detach().clone()
    trainer.step(rgb=rgb, depth=depth, pose=np.eye(4), K=K, iterations=20)
    after = trainer.field.color_grid.table.detach()
    changed = (after != before).any(dim=1)
    stepped = trainer.grid_optimizer.steps > 0
    assert int(stepped.sum()) > 100
    # rows never touched keep their init; touched ones moved (except the few whose corners only ever got
    # weight 0, whose gradient is exactly 0)
    assert not bool((changed & ~stepped).any())
    assert int((stepped & ~changed).sum()) <= 0.01 * int(stepped.sum())
    view = trainer.render(np.eye(4), K, w, h)
    # the two halves render their colors (the grid helps f_c; red left, blue right)
    assert view.color[:, :8, 0].mean() > view.color[:, :8, 2].mean() + 0.2
    assert view.color[:, -8:, 2].mean() > view.color[:, -8:, 0].mean() + 0.2


def _grid_trainer(levels: int = 2, voxel_map: object | None = None) -> object:
    from o2vmap.field.trainer import FieldTrainer

    cfg = FieldConfig()
    cfg.color_grid.levels = levels
    cfg.color_grid.table_size = 2**12
    cfg.sampling.num_rays = 128
    return FieldTrainer(voxel_map or _core.VoxelMap(voxel_size=0.16), cfg)


def _frame(shift: float) -> dict[str, object]:
    h, w = 24, 32
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = (200, 40, 40)
    pose = np.eye(4)
    pose[0, 3] = shift
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    return {"rgb": rgb, "depth": np.full((h, w), 1.5, np.float32), "pose": pose, "K": K, "iterations": 3}


def test_saved_field_state_with_a_grid_continues_identically() -> None:
    import io

    from o2vmap.io.atomic import torch_bytes

    def saved(trainer: object) -> dict[str, object]:
        # through bytes, as the run folder does
        return torch.load(io.BytesIO(torch_bytes(trainer.state_dict())), weights_only=True)

    first = _grid_trainer()
    first.step(**_frame(0.0))
    state = saved(first)
    assert state["grid_optimizer"] is not None
    # the run folder saves the voxel map beside the field state
    second = _grid_trainer(voxel_map=_core.VoxelMap.from_bytes(first.voxel_map.to_bytes()))
    second.load_state_dict(state)
    for trainer in (first, second):
        trainer.step(**_frame(0.05))
    assert torch.equal(first.field.color_grid.table, second.field.color_grid.table)
    assert torch.equal(first.grid_optimizer.steps, second.grid_optimizer.steps)
    assert torch.equal(first.grid_optimizer.exp_avg_sq[0], second.grid_optimizer.exp_avg_sq[0])
    for a, b in zip(first.field.parameters(), second.field.parameters(), strict=True):
        assert torch.equal(a, b)
    plain = _grid_trainer(levels=0)
    plain.step(**_frame(0.0))
    mixed = saved(plain) | {"field": _grid_trainer().field.state_dict()}
    with pytest.raises(ValueError, match="color grid"):
        # a run saved without a grid does not load into a config with one
        _grid_trainer().load_state_dict(mixed)


def test_grid_with_plain_adam_tables_still_trains_the_tables() -> None:
    # optim.row_adam = False: the corner tables take torch Adam on their full gradient while the grid keeps
    # its row-subset Adam (the grid's rows must not switch the tables to gathered copies)
    from o2vmap.field.trainer import FieldTrainer

    cfg = FieldConfig()
    cfg.color_grid.levels = 1
    cfg.color_grid.table_size = 2**10
    cfg.optim.row_adam = False
    cfg.sampling.num_rays = 128
    trainer = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    frame = _frame(0.0)
    trainer.step(**frame | {"iterations": 1})
    before = trainer.field.tables.color.detach().clone()
    trainer.step(**frame)
    assert not torch.equal(before, trainer.field.tables.color.detach())
    assert int(trainer.grid_optimizer.steps.sum()) > 0
