"""TinyViT at any input size: windowed attention with edge padding against a plain per-window loop."""

from __future__ import annotations

import math

import pytest
import torch

from o2vmap.perception.tiny_vit import TinyViT, TinyViTBlock


def _block_reference(block: TinyViTBlock, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """The block by its definition: zero-pad to whole windows, attend window by window, crop, conv, MLP."""
    b, _, c = x.shape
    ws = block.window_size
    ph, pw = math.ceil(h / ws) * ws, math.ceil(w / ws) * ws
    padded = torch.zeros(b, ph, pw, c)
    padded[:, :h, :w] = x.view(b, h, w, c)
    attended = torch.zeros_like(padded)
    for i in range(0, ph, ws):  # loop over windows (test reference only)
        for j in range(0, pw, ws):
            window = padded[:, i : i + ws, j : j + ws].reshape(b, ws * ws, c)
            attended[:, i : i + ws, j : j + ws] = block.attn(window).view(b, ws, ws, c)
    y = x + attended[:, :h, :w].reshape(b, h * w, c)
    y = block.local_conv(y.transpose(1, 2).reshape(b, c, h, w)).view(b, c, h * w).transpose(1, 2)
    return y + block.mlp(y)


@pytest.mark.parametrize("hw", [(7, 7), (9, 12), (14, 14), (20, 5), (3, 8)])
@torch.inference_mode()
def test_window_block_matches_per_window_reference(hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    block = TinyViTBlock(dim=40, num_heads=4, window_size=7, mlp_ratio=2.0).eval()
    with torch.no_grad():
        block.attn.attention_biases.normal_()  # the learned relative-position biases matter
        block.local_conv.bn.running_mean.normal_()
    h, w = hw
    x = torch.randn(2, h * w, 40)
    torch.testing.assert_close(block(x, hw), _block_reference(block, x, h, w), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("hw", [(768, 1024), (448, 448), (240, 320)])
@torch.inference_mode()
def test_encoder_grid_follows_the_input(hw: tuple[int, int]) -> None:
    encoder = TinyViT(img_size=1024).eval()
    out = encoder(torch.zeros(1, 3, *hw))
    assert out.shape == (1, 256, math.ceil(hw[0] / 16), math.ceil(hw[1] / 16))
    assert torch.isfinite(out).all()
