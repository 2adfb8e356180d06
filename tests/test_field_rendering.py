from __future__ import annotations

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import FieldConfig, NeuralField, ray_weights, render_samples
from o2vmap.reference.field import ray_weights_reference


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    _core.set_num_threads(1)


def test_weights_match_reference_on_random_occupancies():
    gen = torch.Generator().manual_seed(0)
    occ = torch.rand(7, 13, generator=gen, dtype=torch.float64)
    occ[2] = 0.0
    occ[3, 5:] = 1.0
    torch.testing.assert_close(ray_weights(occ), ray_weights_reference(occ))


def test_step_occupancy_gives_exact_depth():
    t = torch.linspace(0.5, 3.0, 26).repeat(4, 1)  # step 0.1
    edges = torch.tensor([0.95, 1.55, 2.05, 2.85])
    occ = (t >= edges[:, None]).to(torch.float32)
    w = ray_weights(occ)
    depth = (w * t).sum(1)
    torch.testing.assert_close(depth, torch.tensor([1.0, 1.6, 2.1, 2.9]))
    torch.testing.assert_close(w.sum(1), torch.ones(4))
    # everything after the first occupied sample gets weight 0 (at most the 1e-30 floor of a factor)
    assert torch.all(w[t > edges[:, None] + 0.06] <= 1e-30)


def test_saturated_occupancies_keep_exact_weights_and_logit_gradients():
    # sigmoid saturates to exactly 1.0: the clamped product must match the loop reference and its gradients
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(40, 12, generator=gen) * 3
    logits[::3, 4] = 40.0
    logits[::5, 7:] = 60.0
    upstream = torch.randn(40, 12, generator=gen)
    grads, weights = [], []
    for fn in (ray_weights, ray_weights_reference):
        x = logits.clone().requires_grad_(True)
        occ = torch.sigmoid(x)
        assert bool((occ == 1.0).any())
        w = fn(occ)
        (w * upstream).sum().backward()
        grads.append(x.grad)
        weights.append(w.detach())
    torch.testing.assert_close(weights[0], weights[1], rtol=1e-5, atol=1e-12)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-7)


def test_weights_rows_sum_to_one_minus_transmittance():
    occ = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]])
    w = ray_weights(occ)
    torch.testing.assert_close(w[0], torch.tensor([0.5, 0.25, 0.125]))
    torch.testing.assert_close(w.sum(1), torch.tensor([0.875, 0.0]))


def test_weights_reject_bad_shape():
    with pytest.raises(ValueError, match="occupancy"):
        ray_weights(torch.zeros(5))


def test_render_samples_invalid_and_outside_points_have_zero_weight():
    vm = _core.VoxelMap(voxel_size=0.5)
    vm.allocate_points(np.array([[0.25, 0.25, 1.25]], np.float32))  # voxel z in [1.0, 1.5]
    field = NeuralField(vm, FieldConfig())
    o = torch.tensor([[0.25, 0.25, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    t = torch.tensor([[0.5, 1.1, 1.2, 2.0, 3.0]])
    valid = torch.tensor([[True, True, False, True, False]])
    out = render_samples(field, o, d, t, valid)
    assert out.weights[0, 0] == 0 and out.weights[0, 2] == 0 and out.weights[0, 3] == 0 and out.weights[0, 4] == 0
    assert out.weights[0, 1] > 0
    torch.testing.assert_close(out.depth, out.weights[0, 1:2] * 1.1)
    assert out.color.shape == (1, 3) and bool(((out.color >= 0) & (out.color <= 1)).all())


def test_render_samples_shape_errors():
    vm = _core.VoxelMap(voxel_size=0.5)
    field = NeuralField(vm, FieldConfig())
    with pytest.raises(ValueError, match="origins"):
        render_samples(field, torch.zeros(2, 3), torch.zeros(3, 3), torch.zeros(2, 4), torch.ones(2, 4, dtype=bool))
