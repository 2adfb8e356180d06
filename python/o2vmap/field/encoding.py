"""Positional encodings of world points: Gaussian Fourier features and NeRF frequencies."""

from __future__ import annotations

import math

import torch

from o2vmap.field.config import EncodingConfig


class GaussianFourierEncoding(torch.nn.Module):
    """``gamma(p) = [sin(p B), cos(p B)]`` with a fixed ``B ~ N(0, sigma^2)`` of shape ``(3, F)``."""

    def __init__(self, num_frequencies: int, sigma: float, seed: int = 0) -> None:
        """Draw the frequency matrix.

        Args:
            num_frequencies: F, the number of random frequencies.
            sigma: Standard deviation of the entries of B (radians per meter).
            seed: Seed of B.
        """
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.register_buffer("matrix", torch.randn(3, num_frequencies, generator=gen) * sigma)

    @property
    def out_dim(self) -> int:
        """Length of the encoding."""
        return 2 * int(self.matrix.shape[1])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Encode ``(P, 3)`` points into ``(P, 2F)``."""
        x = points @ self.matrix
        return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


class NerfEncoding(torch.nn.Module):
    """``gamma(p) = [p, sin(2^k pi p), cos(2^k pi p)]`` for ``k < L``."""

    def __init__(self, num_frequencies: int) -> None:
        """Set the number of octaves.

        Args:
            num_frequencies: L, the number of octaves.
        """
        super().__init__()
        self.register_buffer("scales", math.pi * 2.0 ** torch.arange(num_frequencies, dtype=torch.float32))

    @property
    def out_dim(self) -> int:
        """Length of the encoding."""
        return 3 + 6 * int(self.scales.shape[0])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Encode ``(P, 3)`` points into ``(P, 3 + 6L)``."""
        x = (points.unsqueeze(-1) * self.scales).flatten(1)
        return torch.cat([points, torch.sin(x), torch.cos(x)], dim=-1)


class NoEncoding(torch.nn.Module):
    """The empty encoding."""

    out_dim = 0

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Return a ``(P, 0)`` tensor."""
        return points.new_zeros(points.shape[0], 0)


def make_encoding(config: EncodingConfig, seed: int = 0) -> torch.nn.Module:
    """Build the encoding named by ``config.kind``.

    Args:
        config: Encoding settings.
        seed: Seed of random encodings.

    Returns:
        A module with ``out_dim`` and ``forward(points (P, 3)) -> (P, out_dim)``.
    """
    if config.kind == "gaussian":
        return GaussianFourierEncoding(config.num_frequencies, config.sigma, seed)
    if config.kind == "nerf":
        return NerfEncoding(config.num_frequencies)
    if config.kind == "none":
        return NoEncoding()
    raise ValueError(f"config.kind: expected 'gaussian', 'nerf' or 'none', got {config.kind!r}")
