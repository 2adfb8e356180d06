"""The decoders' one-node forward/backward (fused_mlp) against torch autograd of the concatenated input."""

from __future__ import annotations

import pytest
import torch

from o2vmap.field.config import DecoderConfig
from o2vmap.field.decoders import ColorDecoder, MLPDecoder, OccupancyDecoder


def _decoder(in_dim: int, out_dim: int, num_layers: int, skips: tuple[int, ...]) -> MLPDecoder:
    torch.manual_seed(3)
    dec = MLPDecoder(in_dim, out_dim, DecoderConfig(hidden_dim=16, num_layers=num_layers, skips=skips))
    with torch.no_grad():  # biases away from zero so some ReLUs are off and some on
        for p in dec.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return dec.double()


@pytest.mark.parametrize(
    ("num_layers", "skips", "enc_dim"),
    [(5, (2,), 7), (5, (), 7), (4, (1, 3), 5), (1, (), 4), (3, (2,), 0)],
)
def test_outputs_and_every_gradient_equal_plain_autograd(num_layers, skips, enc_dim):
    nf = 6
    dec = _decoder(nf + enc_dim, 3, num_layers, skips)
    gen = torch.Generator().manual_seed(1)
    feature = torch.randn(257, nf, generator=gen, dtype=torch.float64, requires_grad=True)
    encoding = torch.randn(257, enc_dim, generator=gen, dtype=torch.float64)
    upstream = torch.randn(257, 3, generator=gen, dtype=torch.float64)
    params = list(dec.parameters())

    ref = dec(torch.cat([feature, encoding], dim=-1))
    ref_grads = torch.autograd.grad(ref, [feature, *params], upstream)
    out = dec.forward_parts(feature, encoding)
    out_grads = torch.autograd.grad(out, [feature, *params], upstream)

    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    assert ref.abs().max() > 0.1  # a real signal, not all zeros
    for name, a, b in zip(["feature", *[n for n, _ in dec.named_parameters()]], out_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=lambda m, name=name: f"{name}: {m}")


def test_feature_without_grad_and_no_grad_mode():
    dec = _decoder(10, 1, 5, (2,))
    feature = torch.randn(40, 6, dtype=torch.float64)
    encoding = torch.randn(40, 4, dtype=torch.float64)
    ref = dec(torch.cat([feature, encoding], dim=-1))
    out = dec.forward_parts(feature, encoding)  # only the weights need gradients
    (gw,) = torch.autograd.grad(out.sum(), [dec.layers[0].weight])
    (gw_ref,) = torch.autograd.grad(ref.sum(), [dec.layers[0].weight])
    torch.testing.assert_close(gw, gw_ref)
    with torch.no_grad():
        torch.testing.assert_close(dec.forward_parts(feature, encoding), ref.detach())


def test_decoders_use_it_and_keep_their_output_maps():
    cfg = DecoderConfig()
    occ = OccupancyDecoder(64, cfg)
    col = ColorDecoder(96, cfg)
    f, e = torch.randn(30, 32), torch.randn(30, 32)
    torch.testing.assert_close(occ.decode(f, e), occ(torch.cat([f, e], -1)))
    f2 = torch.randn(30, 64)
    torch.testing.assert_close(col.decode(f2, e), col(torch.cat([f2, e], -1)))


def test_wrong_widths_are_named():
    dec = MLPDecoder(10, 1, DecoderConfig(hidden_dim=8, num_layers=3))
    with pytest.raises(ValueError, match="feature, encoding: expected"):
        dec.forward_parts(torch.randn(5, 6), torch.randn(5, 5))
    with pytest.raises(ValueError, match="feature, encoding: expected"):
        dec.forward_parts(torch.randn(5, 6, 1), torch.randn(5, 4))
    with pytest.raises(ValueError, match="feature, encoding: expected"):
        dec.forward_parts(torch.randn(5, 6), torch.randn(4, 4))
