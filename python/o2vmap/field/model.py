"""The field: corner tables + positional encoding + decoders, queried at world points of the voxel map."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from o2vmap.field.config import FieldConfig
from o2vmap.field.decoders import ColorDecoder, OccupancyDecoder
from o2vmap.field.encoding import make_encoding
from o2vmap.field.hashgrid import ColorHashGrid
from o2vmap.field.rows import select_rows
from o2vmap.field.tables import CornerTables, TableRows


class NeuralField(torch.nn.Module):
    """Occupancy and color at world points: trilinear corner features of the holding voxel + encoding -> MLPs.

    Points outside allocated voxels have occupancy 0 and color 0 (and no gradient).

    Attributes:
        voxel_map: The core ``o2vmap._core.VoxelMap`` whose corner ids index the tables.
        tables: Per-corner features.
        encoding: Positional encoding of p.
        occupancy: f_d.
        color: f_c.
        color_grid: The fine color hash grid f_c also reads (None when ``config.color_grid.levels == 0``).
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
        self.color_grid: ColorHashGrid | None = None
        if self.config.color_grid.levels > 0:
            self.color_grid = ColorHashGrid(self.config.color_grid, self.device, self.config.seed + 29)
        with torch.random.fork_rng(devices=[]):  # seeded decoder init without touching the global RNG
            torch.manual_seed(self.config.seed + 1)
            self.occupancy = OccupancyDecoder(in_dim, self.config.decoder)
            color_in = in_dim + (self.config.tables.feature_dim if self.config.decoder.color_uses_geometry else 0)
            color_in += 0 if self.color_grid is None else self.color_grid.out_dim
            self.color = ColorDecoder(color_in, self.config.decoder)
        self.to(self.device)

    def sync_tables(self, optimizer: torch.optim.Optimizer | None = None) -> bool:
        """Grow the tables to the map's corner count, carrying ``optimizer``'s state; True if they grew."""
        return self.tables.grow(int(self.voxel_map.num_corners), optimizer)

    def lookup(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Core trilinear lookup of ``(P, 3)`` points: ``(corner_ids (P,8), weights (P,8), valid (P,))``."""
        pts = np.ascontiguousarray(points.detach().to("cpu", torch.float32).numpy())
        ids, weights, valid = self.voxel_map.corner_lookup(pts)
        dev = self.device
        return (
            torch.from_numpy(ids).to(dev),
            torch.from_numpy(weights).to(dev),
            torch.from_numpy(valid).to(dev),
        )

    def encode(self, points: torch.Tensor, track_rows: bool = False, track_grid: bool = False) -> EncodedPoints:
        """Look up and interpolate the corner features of ``(P, 3)`` world points and encode them.

        Args:
            points: World points on any device (moved to the field's device).
            track_rows: Interpolate from a gathered copy of the touched table rows (``EncodedPoints.rows``)
                instead of the tables, so that an optimiser can update just those rows
                (:class:`o2vmap.field.rows.RowAdam`); the tables then get no gradient.
            track_grid: Make :meth:`decode_color` read the color hash grid from a gathered copy of the rows it
                touches (``EncodedPoints.grid_rows``), for a row-subset step of the grid; the grid table then
                gets no gradient.

        Returns:
            The points inside allocated voxels with their features and encodings.
        """
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected shape (P, 3), got {tuple(points.shape)}")
        points = points.to(self.device, torch.float32)
        n = points.shape[0]
        if n == 0:
            z = points.new_zeros(0, self.tables.feature_dim)
            empty = torch.zeros(0, dtype=torch.long, device=self.device)
            return EncodedPoints(n, empty, z, z, z[:, :0], points=points, track_grid=track_grid)
        self.sync_tables()
        ids, weights, valid = self.lookup(points)
        idx = torch.nonzero(valid, as_tuple=True)[0]
        ids, weights = ids.index_select(0, idx), weights.index_select(0, idx)
        rows = None
        if track_rows:
            rows = self.tables.gather(ids)
            geo, colf = self.tables.interpolate_rows(rows, weights)
        else:
            geo, colf = self.tables.interpolate(ids, weights)
        pts = points.index_select(0, idx)
        return EncodedPoints(n, idx, geo, colf, self.encoding(pts), rows, pts, track_grid)

    def decode_occupancy(self, enc: EncodedPoints) -> torch.Tensor:
        """Occupancy ``(P,)`` in [0, 1] of encoded points (0 outside allocated voxels)."""
        occ = enc.geometry.new_zeros(enc.num_points)
        if enc.index.numel() == 0:
            return occ
        return occ.index_copy(0, enc.index, self.occupancy.decode(enc.geometry, enc.encoding))

    def decode_color(self, enc: EncodedPoints, subset: torch.Tensor | None = None) -> torch.Tensor:
        """Color ``(P, 3)`` in [0, 1] of encoded points (0 outside allocated voxels or outside ``subset``).

        Args:
            enc: Encoded points.
            subset: Optional bool mask over the ``enc.index`` rows: decode only those (saves work where the
                ray weight is negligible).
        """
        col = enc.color.new_zeros(enc.num_points, 3)
        idx, cf, geo, pe, pts = enc.index, enc.color, enc.geometry, enc.encoding, enc.points
        if subset is not None:  # select before concatenating: no full-size copy
            keep = torch.nonzero(subset, as_tuple=True)[0]
            idx, cf, geo, pe, pts = (select_rows(x, keep) for x in (idx, cf, geo, pe, pts))
        if idx.numel() == 0:
            return col
        if self.config.decoder.color_uses_geometry:
            cf = torch.cat([cf, geo], dim=-1)
        if self.color_grid is not None:
            corners = self.color_grid.lookup(pts)
            gathered = self.color_grid.gather(corners) if enc.track_grid else None
            enc.grid_rows = gathered
            cf = torch.cat([cf, self.color_grid.interpolate(corners, gathered)], dim=-1)
        return col.index_copy(0, idx, self.color.decode(cf, pe))

    def forward(self, points: torch.Tensor, need_color: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupancy ``(P,)`` and color ``(P, 3)`` at ``(P, 3)`` world points, in one batched pass.

        Args:
            points: World points on any device (moved to the field's device).
            need_color: When False the color decoder is skipped and zeros are returned.

        Returns:
            ``(occupancy in [0, 1], color in [0, 1])``; both 0 outside allocated voxels.
        """
        enc = self.encode(points)
        occ = self.decode_occupancy(enc)
        col = self.decode_color(enc) if need_color else occ.new_zeros(enc.num_points, 3)
        return occ, col


@dataclass
class EncodedPoints:
    """Points after the corner lookup: those inside allocated voxels with interpolated features and encodings."""

    num_points: int
    """P, the number of queried points."""
    index: torch.Tensor
    """``(V,)`` int64 positions (among the P) of the points inside allocated voxels."""
    geometry: torch.Tensor
    """``(V, feature_dim)`` interpolated phi_d."""
    color: torch.Tensor
    """``(V, feature_dim)`` interpolated phi_c."""
    encoding: torch.Tensor
    """``(V, E)`` positional encodings."""
    rows: TableRows | None = None
    """The gathered table rows the features came from (``encode(..., track_rows=True)``), else None."""
    points: torch.Tensor | None = None
    """``(V, 3)`` the points inside allocated voxels (world coordinates, on the field's device)."""
    track_grid: bool = False
    """Whether :meth:`NeuralField.decode_color` gathers the color grid rows it reads (``encode(...,
    track_grid=True)``)."""
    grid_rows: TableRows | None = None
    """The color hash grid rows :meth:`NeuralField.decode_color` gathered (with ``track_grid``), else None."""
