"""The field: corner tables + positional encoding + decoders, queried at world points of the sparse voxel map."""

from __future__ import annotations

import numpy as np
import torch

from o2vmap.field.config import FieldConfig
from o2vmap.field.decoders import ColorDecoder, OccupancyDecoder
from o2vmap.field.encoding import make_encoding
from o2vmap.field.tables import CornerTables


class NeuralField(torch.nn.Module):
    """Occupancy and color at world points: trilinear corner features of the holding voxel + encoding -> MLPs.

    Points outside allocated voxels have occupancy 0 and color 0 (and no gradient).

    Attributes:
        voxel_map: The core ``o2vmap._core.VoxelMap`` whose corner ids index the tables.
        tables: Per-corner features.
        encoding: Positional encoding of p.
        occupancy: f_d.
        color: f_c.
    """

    def __init__(self, voxel_map: object, config: FieldConfig | None = None) -> None:
        """Build the field on ``config.device``.

        Args:
            voxel_map: An ``o2vmap._core.VoxelMap`` (anything with ``corner_lookup`` and ``num_corners``).
            config: Field settings (defaults when None).
        """
        super().__init__()
        self.config = config or FieldConfig()
        self.voxel_map = voxel_map
        self.device = torch.device(self.config.device)
        self.tables = CornerTables(self.config.tables, self.device, self.config.seed)
        self.encoding = make_encoding(self.config.encoding, self.config.seed + 17)
        in_dim = self.config.tables.feature_dim + self.encoding.out_dim
        with torch.random.fork_rng(devices=[]):  # seeded decoder init without touching the global RNG
            torch.manual_seed(self.config.seed + 1)
            self.occupancy = OccupancyDecoder(in_dim, self.config.decoder)
            self.color = ColorDecoder(in_dim, self.config.decoder)
        self.to(self.device)

    def sync_tables(self, optimizer: torch.optim.Optimizer | None = None) -> bool:
        """Grow the tables to the map's corner count, carrying ``optimizer``'s state over. True if they grew."""
        return self.tables.grow(int(self.voxel_map.num_corners), optimizer)

    def lookup(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Core trilinear lookup of ``(P, 3)`` points: ``(corner_ids (P,8), weights (P,8), valid (P,))`` on device."""
        pts = np.ascontiguousarray(points.detach().to("cpu", torch.float32).numpy())
        ids, weights, valid = self.voxel_map.corner_lookup(pts)
        dev = self.device
        return (
            torch.from_numpy(ids).to(dev),
            torch.from_numpy(weights).to(dev),
            torch.from_numpy(valid).to(dev),
        )

    def forward(self, points: torch.Tensor, need_color: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupancy ``(P,)`` and color ``(P, 3)`` at ``(P, 3)`` world points, in one batched pass.

        Args:
            points: World points on any device (moved to the field's device).
            need_color: When False the color decoder is skipped and zeros are returned.

        Returns:
            ``(occupancy in [0, 1], color in [0, 1])``; both 0 outside allocated voxels.
        """
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected shape (P, 3), got {tuple(points.shape)}")
        points = points.to(self.device, torch.float32)
        n = points.shape[0]
        occ = points.new_zeros(n)
        col = points.new_zeros(n, 3)
        if n == 0:
            return occ, col
        self.sync_tables()
        ids, weights, valid = self.lookup(points)
        idx = torch.nonzero(valid, as_tuple=True)[0]
        if idx.numel() == 0:
            return occ, col
        p = points[idx]
        geo, colf = self.tables.interpolate(ids[idx], weights[idx])
        enc = self.encoding(p)
        occ = occ.index_put((idx,), self.occupancy(torch.cat([geo, enc], dim=-1)))
        if need_color:
            col = col.index_put((idx,), self.color(torch.cat([colf, enc], dim=-1)))
        return occ, col
