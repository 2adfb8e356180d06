"""One autograd node for a whole decoder MLP, with a hand-written backward (the training fast path).

Torch autograd runs a decoder of ``L`` hidden layers as ~``3 L`` nodes, each with its own passes over the
``(P, hidden)`` activations (split input products summed, bias, ReLU, and in the backward ReLU masks, gradient
sums, bias sums). On the CPU these memory-bound passes cost as much as the matrix products themselves. Here the
forward accumulates every part of a layer into one buffer with ``addmm_`` and rectifies in place; the backward
masks the gradient in place, accumulates the feature gradient with ``addmm_``, and computes each weight's gradient
with one product per input part. The positional encoding gets no gradient (a fixed function of the point).

The plain reference is :meth:`o2vmap.field.decoders.MLPDecoder.forward` of the concatenated input under torch
autograd; ``tests/test_field_fused_mlp.py`` compares outputs and every gradient.
"""

from __future__ import annotations

from typing import Any

import torch


def fused_mlp(
    feature: torch.Tensor,
    encoding: torch.Tensor,
    weights: list[torch.Tensor],
    biases: list[torch.Tensor],
    skips: tuple[int, ...],
) -> torch.Tensor:
    """Logits of an MLP with ReLU hidden layers on ``cat([feature, encoding])``, in one autograd node.

    Layer ``i`` (of ``len(weights) - 1`` hidden layers, then the linear output layer) reads the previous hidden
    state, and, for ``i == 0`` or ``i in skips``, the decoder input ``[feature, encoding]`` (the skip layers'
    weight columns are ``[hidden | feature | encoding]``, as ``cat([h, x])`` in
    :meth:`o2vmap.field.decoders.MLPDecoder.forward`).

    Args:
        feature: ``(P, F)`` interpolated features (differentiated).
        encoding: ``(P, E)`` positional encoding (not differentiated; ``E`` may be 0).
        weights: Per layer ``(out, in)`` weights, hidden layers first, the output layer last.
        biases: Per layer ``(out,)`` biases.
        skips: Hidden layers (> 0) that re-read the input.

    Returns:
        ``(P, out)`` logits.
    """
    return _FusedMLP.apply(feature, encoding.detach(), tuple(skips), len(weights), *weights, *biases)


class _FusedMLP(torch.autograd.Function):
    """Forward and backward of :func:`fused_mlp` (see the module docstring)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        feature: torch.Tensor,
        encoding: torch.Tensor,
        skips: tuple[int, ...],
        n_layers: int,
        *params: torch.Tensor,
    ) -> torch.Tensor:
        weights, biases = params[:n_layers], params[n_layers:]
        nf, ne = feature.shape[1], encoding.shape[1]
        hidden: list[torch.Tensor] = []
        h = None
        for i in range(n_layers - 1):
            w, b = weights[i], biases[i]
            lead = 0 if h is None else h.shape[1]
            z = torch.addmm(b, h, w[:, :lead].t()) if h is not None else None
            if h is None or i in skips:
                part = w[:, lead : lead + nf].t()
                z = torch.addmm(b, feature, part) if z is None else z.addmm_(feature, part)
                if ne:
                    z.addmm_(encoding, w[:, lead + nf :].t())
            h = z.relu_()
            hidden.append(h)
        out = torch.addmm(biases[-1], h, weights[-1].t())
        ctx.skips = skips
        ctx.n_layers = n_layers
        ctx.shapes = (nf, ne)
        ctx.save_for_backward(feature, encoding, *hidden, *weights)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        n_layers, skips = ctx.n_layers, ctx.skips
        nf, ne = ctx.shapes
        saved = ctx.saved_tensors
        feature, encoding = saved[0], saved[1]
        hidden = list(saved[2 : 2 + n_layers - 1])
        weights = saved[2 + n_layers - 1 :]
        grad_out = grad_out.contiguous()
        grad_w: list[torch.Tensor | None] = [None] * n_layers
        grad_b: list[torch.Tensor | None] = [None] * n_layers
        need_feature = ctx.needs_input_grad[0]
        grad_feature = None
        # output layer
        grad_w[-1] = grad_out.t().mm(hidden[-1])
        grad_b[-1] = grad_out.sum(0)
        g = grad_out.mm(weights[-1])
        for i in range(n_layers - 2, -1, -1):
            h = hidden[i]
            # ReLU: the gradient where the output is positive (in place; the vectorised kernel of torch's own
            # ReLU backward, ~20x faster on the CPU than masked_fill_ of a comparison)
            torch.ops.aten.threshold_backward.grad_input(g, h, 0.0, grad_input=g)
            w = weights[i]
            grad_b[i] = g.sum(0)
            reads_input = i == 0 or i in skips
            lead = 0 if i == 0 else hidden[i - 1].shape[1]
            parts = []
            if i > 0:
                parts.append(g.t().mm(hidden[i - 1]))
            if reads_input:
                parts.append(g.t().mm(feature))
                if ne:
                    parts.append(g.t().mm(encoding))
                if need_feature:
                    part = w[:, lead : lead + nf]
                    grad_feature = g.mm(part) if grad_feature is None else grad_feature.addmm_(g, part)
            grad_w[i] = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
            if i > 0:
                g = g.mm(w[:, :lead])
        return (grad_feature, None, None, None, *grad_w, *grad_b)
