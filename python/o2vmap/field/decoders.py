"""ConvONet / NICE-SLAM style MLP decoders: occupancy f_d and color f_c."""

from __future__ import annotations

import torch

from o2vmap.field.config import DecoderConfig
from o2vmap.field.fused_mlp import fused_mlp


class MLPDecoder(torch.nn.Module):
    """An MLP with ReLU hidden layers and skip connections re-feeding the input.

    Hidden layer ``i`` in ``skips`` takes ``cat(h, x)`` where ``x`` is the decoder input.
    """

    def __init__(self, in_dim: int, out_dim: int, config: DecoderConfig) -> None:
        """Build the layers.

        Args:
            in_dim: Input length (feature + positional encoding).
            out_dim: Output length (1 for occupancy, 3 for color).
            config: Decoder settings.
        """
        super().__init__()
        if config.num_layers < 1:
            raise ValueError(f"config.num_layers: expected >= 1, got {config.num_layers}")
        if config.hidden_dim < 1:
            raise ValueError(f"config.hidden_dim: expected >= 1, got {config.hidden_dim}")
        self.skips = tuple(int(s) for s in config.skips if 0 < int(s) < config.num_layers)
        layers = []
        for i in range(config.num_layers):
            d_in = in_dim if i == 0 else config.hidden_dim
            if i in self.skips:
                d_in += in_dim
            layers.append(torch.nn.Linear(d_in, config.hidden_dim))
        self.layers = torch.nn.ModuleList(layers)
        self.output = torch.nn.Linear(config.hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(P, in_dim)`` to ``(P, out_dim)`` logits."""
        h = x
        for i, layer in enumerate(self.layers):
            if i in self.skips:
                h = torch.cat([h, x], dim=-1)
            h = torch.relu_(layer(h))
        return self.output(h)

    def forward_parts(self, feature: torch.Tensor, encoding: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` of ``cat([feature, encoding])`` without concatenating, in one autograd node.

        The input and skip layers apply their weight's column blocks to each part, accumulated in one buffer
        (:func:`o2vmap.field.fused_mlp.fused_mlp`, a hand-written backward); no ``(P, in_dim)`` copies are made
        and no gradient is computed for ``encoding`` (a fixed function of p).

        Args:
            feature: ``(P, F)`` interpolated feature (differentiated).
            encoding: ``(P, in_dim - F)`` positional encoding (not differentiated).

        Returns:
            ``(P, out_dim)`` logits, equal to ``forward(cat([feature, encoding], -1))``.
        """
        expected = self.layers[0].weight.shape[1]
        if (
            feature.ndim != 2
            or encoding.ndim != 2
            or feature.shape[0] != encoding.shape[0]
            or feature.shape[1] + encoding.shape[1] != expected
        ):
            raise ValueError(
                f"feature, encoding: expected (P, F) and (P, {expected} - F), got {tuple(feature.shape)} and "
                f"{tuple(encoding.shape)}"
            )
        layers = [*self.layers, self.output]
        return fused_mlp(
            feature, encoding, [layer.weight for layer in layers], [layer.bias for layer in layers], self.skips
        )


class OccupancyDecoder(MLPDecoder):
    """f_d: interpolated geometry feature + encoding -> occupancy in [0, 1] (sigmoid)."""

    def __init__(self, in_dim: int, config: DecoderConfig) -> None:
        """Build the decoder with the output bias set to ``config.occupancy_bias``."""
        super().__init__(in_dim, 1, config)
        with torch.no_grad():
            self.output.bias.fill_(config.occupancy_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Return ``(P,)`` occupancies in [0, 1]."""
        return torch.sigmoid(super().forward(x)).squeeze(-1)

    def decode(self, feature: torch.Tensor, encoding: torch.Tensor) -> torch.Tensor:
        """``(P,)`` occupancies of ``cat([feature, encoding])`` (see :meth:`MLPDecoder.forward_parts`)."""
        return torch.sigmoid(self.forward_parts(feature, encoding)).squeeze(-1)


class ColorDecoder(MLPDecoder):
    """f_c: interpolated color feature + encoding -> RGB in [0, 1] (sigmoid)."""

    def __init__(self, in_dim: int, config: DecoderConfig) -> None:
        """Build the decoder."""
        super().__init__(in_dim, 3, config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Return ``(P, 3)`` colors in [0, 1]."""
        return torch.sigmoid(super().forward(x))

    def decode(self, feature: torch.Tensor, encoding: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` colors of ``cat([feature, encoding])`` (see :meth:`MLPDecoder.forward_parts`)."""
        return torch.sigmoid(self.forward_parts(feature, encoding))
