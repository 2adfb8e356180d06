from __future__ import annotations

import numpy as np
import pytest
import torch

from o2vmap.field.losses import color_loss, depth_loss, mapping_loss, occupancy_bce


def test_mapping_loss_equals_formula():
    gen = torch.Generator().manual_seed(1)
    d = torch.rand(50, generator=gen, dtype=torch.float64) * 3
    d_gt = torch.rand(50, generator=gen, dtype=torch.float64) * 3
    d_gt[::7] = 0.0
    d_gt[3] = float("nan")
    c = torch.rand(50, 3, generator=gen, dtype=torch.float64)
    c_gt = torch.rand(50, 3, generator=gen, dtype=torch.float64)
    loss, parts = mapping_loss(d, c, d_gt, c_gt, lambda_color=0.2)
    valid = [i for i in range(50) if i % 7 != 0 and i != 3]
    ld = sum((float(d[i]) - float(d_gt[i])) ** 2 for i in valid) / len(valid)
    lc = sum(sum((float(c[i, k]) - float(c_gt[i, k])) ** 2 for k in range(3)) for i in range(50)) / 50
    assert float(loss) == pytest.approx(ld + 0.2 * lc, rel=1e-12)
    assert parts["depth"] == pytest.approx(ld) and parts["color"] == pytest.approx(lc)


def test_depth_loss_without_valid_rays_is_zero_and_differentiable():
    d = torch.ones(4, requires_grad=True)
    loss = depth_loss(d, torch.zeros(4))
    loss.backward()
    assert float(loss.detach()) == 0.0 and d.grad is not None


def test_loss_shape_errors():
    with pytest.raises(ValueError, match="rendered"):
        depth_loss(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="rendered"):
        color_loss(torch.zeros(3, 3), torch.zeros(3, 4))


def test_occupancy_bce_matches_torch():
    o = torch.tensor([0.2, 0.9])
    y = torch.tensor([0.0, 1.0])
    assert float(occupancy_bce(o, y)) == pytest.approx(-(np.log(0.8) + np.log(0.9)) / 2)
