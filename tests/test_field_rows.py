"""Fast paths of the corner tables against plain references: row sums vs embedding_bag, RowAdam vs Adam."""

from __future__ import annotations

import pytest
import torch

from o2vmap.field import CornerTables, TableConfig
from o2vmap.field.rows import RowAdam, select_rows, touched_rows, weighted_row_sum
from o2vmap.reference.field import interpolate_reference


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


@pytest.mark.parametrize("use_core", [True, False])
@pytest.mark.parametrize(("num_rows", "points"), [(50, 400), (70000, 400), (3000, 24000)])
def test_weighted_row_sum_matches_reference_values_and_grads(num_rows, points, use_core, monkeypatch):
    # (3000, 24000): the core backward runs in parallel pieces (24000 x 8 x 6 >= 2^20 multiply-adds) on 2+ threads
    from o2vmap.field import rows as rows_module

    if not use_core:
        monkeypatch.setattr(rows_module, "_core_scatter", None)
    gen = torch.Generator().manual_seed(0)
    table = torch.randn(num_rows, 6, generator=gen, requires_grad=True)
    ids = torch.randint(0, min(num_rows, 300 if points < 1000 else num_rows), (points, 8), generator=gen)
    ids[0] = 3  # repeated ids within a row
    weights = torch.rand(points, 8, generator=gen)
    grad = torch.randn(points, 6, generator=gen)
    out = weighted_row_sum(table, ids, weights)
    (fast,) = torch.autograd.grad(out, table, grad)
    ref_out = interpolate_reference(table, ids, weights)
    (ref,) = torch.autograd.grad(ref_out, table, grad)
    torch.testing.assert_close(out, ref_out)
    torch.testing.assert_close(fast, ref)


def test_weighted_row_sum_empty_and_shape_errors():
    table = torch.randn(5, 3, requires_grad=True)
    out = weighted_row_sum(table, torch.zeros(0, 8, dtype=torch.long), torch.zeros(0, 8))
    assert out.shape == (0, 3)
    out.sum().backward()
    with pytest.raises(ValueError, match="ids, weights"):
        weighted_row_sum(table, torch.zeros(2, 8, dtype=torch.long), torch.zeros(2, 4))


def test_select_rows_matches_index_select_values_and_grads():
    gen = torch.Generator().manual_seed(3)
    base = torch.randn(50, 6, generator=gen)
    index = torch.randperm(50, generator=gen)[:17]
    upstream = torch.randn(17, 3, generator=gen)
    grads = []
    for select in (select_rows, lambda x, i: x.index_select(0, i)):
        leaf = base.clone().requires_grad_(True)
        # a strided view as input, as the interpolated features are
        out = select(leaf[:, 1:4], index)
        (out * upstream).sum().backward()
        grads.append((out.detach(), leaf.grad))
    assert torch.equal(grads[0][0], grads[1][0])
    assert torch.equal(grads[0][1], grads[1][1])
    assert grads[0][1][index, 1:4].abs().sum() > 0


def test_select_rows_without_grad_and_bad_index():
    x = torch.arange(12.0).reshape(6, 2)
    assert torch.equal(select_rows(x, torch.tensor([4, 1])), x[[4, 1]])
    with torch.no_grad():
        y = select_rows(x.clone().requires_grad_(True), torch.tensor([0]))
    assert not y.requires_grad
    with pytest.raises(ValueError, match="index"):
        select_rows(x, torch.tensor([[0, 1]]))


def test_touched_rows_renumbers_ids():
    ids = torch.tensor([[7, 2, 2, 9], [9, 0, 7, 7]])
    rows, local = touched_rows(ids, 12)
    assert rows.tolist() == [0, 2, 7, 9]
    assert torch.equal(rows[local], ids)


def test_gathered_rows_give_the_tables_features_and_grads():
    tables = CornerTables(TableConfig(feature_dim=4, initial_capacity=32), seed=2)
    gen = torch.Generator().manual_seed(1)
    ids = torch.randint(0, 32, (50, 8), generator=gen)
    w = torch.rand(50, 8, generator=gen)
    geo, col = tables.interpolate(ids, w)
    (geo.sum() + (col**2).sum()).backward()
    rows = tables.gather(ids)
    geo2, col2 = tables.interpolate_rows(rows, w)
    (geo2.sum() + (col2**2).sum()).backward()
    torch.testing.assert_close(geo2, geo)
    torch.testing.assert_close(col2, col)
    g_geo, g_col = rows.grads(4)
    torch.testing.assert_close(g_geo, tables.geometry.grad[rows.rows])
    torch.testing.assert_close(g_col, tables.color.grad[rows.rows])
    untouched = torch.ones(32, dtype=torch.bool)
    untouched[rows.rows] = False
    assert torch.all(tables.geometry.grad[untouched] == 0)


def test_row_adam_equals_torch_adam_on_the_touched_rows():
    gen = torch.Generator().manual_seed(0)
    table_a = torch.randn(10, 3, generator=gen)
    table_b = torch.randn(10, 2, generator=gen)
    opt = RowAdam(lr=0.05)
    # rows 1, 4, 6 are touched at every step: each equals torch Adam on a parameter of those rows alone
    rows = torch.tensor([1, 4, 6])
    ref_a = torch.nn.Parameter(table_a[rows].clone())
    ref_b = torch.nn.Parameter(table_b[rows].clone())
    ref_opt = torch.optim.Adam([ref_a, ref_b], lr=0.05)
    # row 8 is touched only at steps 2 and 4: it equals its own Adam stepped twice
    solo = torch.nn.Parameter(table_a[8:9].clone())
    solo_opt = torch.optim.Adam([solo], lr=0.05)
    before = table_a.clone()
    for it in range(5):
        ga = torch.randn(3, 3, generator=gen)
        gb = torch.randn(3, 2, generator=gen)
        g8 = torch.randn(1, 3, generator=gen)
        if it in (2, 4):
            opt.step(
                [table_a, table_b], torch.cat([rows, torch.tensor([8])]), [torch.cat([ga, g8]), torch.cat([gb, gb[:1]])]
            )
            solo.grad = g8
            solo_opt.step()
        else:
            opt.step([table_a, table_b], rows, [ga, gb])
        ref_a.grad, ref_b.grad = ga, gb
        ref_opt.step()
    torch.testing.assert_close(table_a[rows], ref_a.detach())
    torch.testing.assert_close(table_b[rows], ref_b.detach())
    torch.testing.assert_close(table_a[8:9], solo.detach())
    for r in (0, 2, 3, 5, 7, 9):
        assert torch.equal(table_a[r], before[r])


def test_row_adam_grows_with_the_tables():
    opt = RowAdam(lr=0.1)
    table = torch.zeros(4, 2)
    opt.step([table], torch.tensor([1]), [torch.ones(1, 2)])
    bigger = torch.cat([table, torch.zeros(4, 2)])
    opt.step([bigger], torch.tensor([1, 6]), [torch.ones(2, 2)])
    assert opt.steps.tolist() == [0, 2, 0, 0, 0, 0, 1, 0]
    assert opt.exp_avg[0].shape == (8, 2)
    torch.testing.assert_close(bigger[6], torch.full((2,), -0.1))
    with pytest.raises(ValueError, match="lr"):
        RowAdam(lr=0.0)
    with pytest.raises(ValueError, match="grads"):
        opt.step([bigger], torch.tensor([1]), [])
    for fast in (True, False):  # a wrongly shaped gradient is refused before any step count moves
        other = RowAdam(lr=0.1, fast=fast)
        other.step([bigger], torch.tensor([1]), [torch.ones(1, 2)])
        with pytest.raises(ValueError, match="grads: expected shape"):
            other.step([bigger], torch.tensor([1, 6]), [torch.ones(2, 3)])
        assert other.steps.tolist() == [0, 1, 0, 0, 0, 0, 0, 0]


@pytest.mark.parametrize("skips", [(2,), (), (1, 3)])
def test_decoder_forward_parts_matches_concatenated_forward(skips):
    from o2vmap.field.config import DecoderConfig
    from o2vmap.field.decoders import MLPDecoder

    torch.manual_seed(0)
    dec = MLPDecoder(10, 3, DecoderConfig(hidden_dim=8, num_layers=4, skips=skips))
    feature = torch.randn(20, 6, requires_grad=True)
    encoding = torch.randn(20, 4)
    ref = dec(torch.cat([feature, encoding], dim=-1))
    g_ref = torch.autograd.grad(ref.square().sum(), [feature, *dec.parameters()])
    out = dec.forward_parts(feature, encoding)
    g_out = torch.autograd.grad(out.square().sum(), [feature, *dec.parameters()])
    torch.testing.assert_close(out, ref)
    for a, b in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(a, b)


def test_row_adam_state_round_trips_and_continues_identically():
    torch.manual_seed(0)
    a, b = torch.randn(6, 3), None
    opt = RowAdam(lr=0.05)
    rows = torch.tensor([1, 4])
    opt.step([a], rows, [torch.randn(2, 3)])
    b = a.clone()
    twin = RowAdam(lr=1.0)
    twin.load_state_dict(opt.state_dict())
    g = torch.randn(2, 3)
    opt.step([a], rows, [g])
    twin.step([b], rows, [g.clone()])
    assert torch.equal(a, b)
    assert torch.equal(opt.steps, twin.steps)
    with pytest.raises(ValueError, match="state"):
        twin.load_state_dict({"lr": 0.1})
