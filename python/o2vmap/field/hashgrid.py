"""A multi-resolution spatial hash grid of color features (Instant-NGP style), finer than the voxel corners.

The corner tables hold one color feature per corner of the 16 cm (8 cm where split) voxels, so the color field
cannot hold texture finer than that. The hash grid adds, for ``levels`` cell sizes ``cell, cell / scale, ...``,
a trilinear feature of ``features`` values per level from a table of ``table_size`` rows per level, indexed by a
spatial hash of the cell corner (no collision handling: the decoder, which also reads the corner features,
sorts colliding cells out, as in Instant-NGP). Rows start near zero, so a cell never trained adds nothing.
The trainer updates only the rows a step touches (:class:`o2vmap.field.rows.RowAdam`).

On the CPU the corner hashing, the row renumbering and the backward scatter run in the core
(``o2vmap._core.hash_grid_corners`` / ``scatter_weighted_rows``); :meth:`ColorHashGrid.corners` and the torch
backward of :func:`grid_row_sum` are the plain reference (and the path on other devices), compared in
``tests/test_field_hashgrid.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from o2vmap.field.config import ColorGridConfig
from o2vmap.field.rows import core_scatter_rows, touched_rows
from o2vmap.field.tables import TableRows

try:  # the core's fast paths (CPU); the torch code below is the reference and the path on other devices
    from o2vmap._core import hash_grid_corners as _core_hash
except ImportError:  # an extension built before the hash grid existed
    _core_hash = None

HASH_PRIMES = (1, 2654435761, 805459861)
"""Per-axis multipliers of the spatial hash ``(x p0 + y p1 + z p2) mod table_size`` (Instant-NGP's primes; it
combines the products with xor, which on surface-like point sets collides about twice as often as a random
hash, the sum does not)."""

_OFFSETS = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.int64)
"""The 8 cell corners as (dx, dy, dz), corner c = 4 dx + 2 dy + dz."""


class ColorHashGrid(torch.nn.Module):
    """Hashed multi-resolution trilinear color features.

    Attributes:
        table: ``(levels * table_size, features)`` parameter; level ``l`` owns rows
            ``[l * table_size, (l + 1) * table_size)``.
        cell_sizes: Cell edge (meters) of each level, coarsest first.
    """

    def __init__(self, config: ColorGridConfig, device: torch.device | str = "cpu", seed: int = 0) -> None:
        """Create the table.

        Args:
            config: Grid settings (``config.levels > 0``).
            device: Torch device of the table.
            seed: Seed of the row initialisation.
        """
        super().__init__()
        if config.levels <= 0:
            raise ValueError(f"config.levels: expected > 0 for a grid, got {config.levels}")
        if config.features <= 0:
            raise ValueError(f"config.features: expected > 0, got {config.features}")
        if config.table_size <= 0 or config.table_size & (config.table_size - 1):
            raise ValueError(f"config.table_size: expected a power of two, got {config.table_size}")
        if not config.cell > 0 or not config.scale > 1:
            raise ValueError(f"config.cell, config.scale: expected > 0 and > 1, got {config.cell}, {config.scale}")
        self.config = config
        self.cell_sizes = tuple(float(config.cell) / float(config.scale) ** lvl for lvl in range(config.levels))
        gen = torch.Generator().manual_seed(seed)
        init = (torch.rand(config.levels * config.table_size, config.features, generator=gen) * 2 - 1) * config.init
        self.table = torch.nn.Parameter(init.to(device))

    @property
    def out_dim(self) -> int:
        """Length of the feature of a point (levels x features)."""
        return self.config.levels * self.config.features

    def corners(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows and trilinear weights of the 8 cell corners of every level.

        Args:
            points: ``(P, 3)`` float world points.

        Returns:
            ``(rows (P, levels, 8) int64, weights (P, levels, 8))`` with ``weights`` in the points' dtype.
        """
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected shape (P, 3), got {tuple(points.shape)}")
        size = self.config.table_size
        offsets = _OFFSETS.to(points.device)
        primes = torch.tensor(HASH_PRIMES, dtype=torch.int64, device=points.device)
        rows, weights = [], []
        p64 = points.to(torch.float64)
        for lvl, cell in enumerate(self.cell_sizes):
            x = p64 / cell
            base = torch.floor(x)
            frac = (x - base).to(points.dtype)
            c = base.to(torch.int64)[:, None, :] + offsets  # (P, 8, 3)
            h = (c * primes).sum(dim=-1)
            rows.append(torch.bitwise_and(h, size - 1) + lvl * size)
            f = frac[:, None, :]
            w = torch.where(offsets.bool(), f, 1.0 - f).prod(dim=-1)  # (P, 8)
            weights.append(w)
        return torch.stack(rows, dim=1), torch.stack(weights, dim=1)

    def lookup(self, points: torch.Tensor) -> GridCorners:
        """The distinct rows the points' corners touch, the corners renumbered into them, and the weights.

        On the CPU this is one call of the core (``o2vmap._core.hash_grid_corners``); elsewhere
        :meth:`corners` plus a renumbering on the device (the same rows, also ascending).

        Args:
            points: ``(P, 3)`` float world points.
        """
        if points.device.type == "cpu" and _core_hash is not None:
            pts = np.ascontiguousarray(points.detach().to(torch.float32).numpy())
            rows, local, weights = _core_hash(pts, list(self.cell_sizes), int(self.config.table_size))
            return GridCorners(torch.from_numpy(rows), torch.from_numpy(local), torch.from_numpy(weights))
        rows, weights = self.corners(points)
        uniq, local = touched_rows(rows.reshape(rows.shape[0], -1), int(self.table.shape[0]))
        return GridCorners(uniq, local.reshape(rows.shape), weights)

    def gather(self, corners: GridCorners) -> TableRows:
        """Copy the touched rows into a leaf tensor that requires grad (for a row-subset optimiser step)."""
        leaf = self.table.detach().index_select(0, corners.rows).requires_grad_(True)
        return TableRows(corners.rows, corners.local, leaf)

    def interpolate(self, corners: GridCorners, gathered: TableRows | None = None) -> torch.Tensor:
        """Per-level trilinear features, concatenated coarsest first.

        Args:
            corners: From :meth:`lookup`.
            gathered: Rows from :meth:`gather` on the same corners: interpolate from (and differentiate into)
                that copy instead of :attr:`table`.

        Returns:
            ``(P, levels * features)``.
        """
        values = gathered.values if gathered is not None else self.table[corners.rows]
        return grid_row_sum(values, corners.local, corners.weights.to(values.dtype))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``(P, levels * features)`` features of ``(P, 3)`` points (differentiable in :attr:`table`)."""
        return self.interpolate(self.lookup(points))


@dataclass
class GridCorners:
    """The corners of a batch of points on every level, renumbered into the distinct rows they touch."""

    rows: torch.Tensor
    """``(U,)`` int64 distinct table rows."""
    local: torch.Tensor
    """``(P, levels, 8)`` int64 indices into :attr:`rows`."""
    weights: torch.Tensor
    """``(P, levels, 8)`` trilinear weights."""


class _GridRowSum(torch.autograd.Function):
    """``out[p, l] = sum_c weights[p, l, c] * values[local[p, l, c]]``; the backward scatters in the core."""

    @staticmethod
    def forward(ctx: object, values: torch.Tensor, local: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Weighted sums of 8 rows per point and level, ``(P, levels * F)``."""
        ctx.save_for_backward(local, weights)
        ctx.num_rows = values.shape[0]
        p, levels = local.shape[0], local.shape[1]
        out = torch.nn.functional.embedding_bag(
            local.reshape(p * levels, 8), values, per_sample_weights=weights.reshape(p * levels, 8), mode="sum"
        )
        return out.reshape(p, levels * values.shape[1])

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> tuple[torch.Tensor | None, None, None]:
        """Gradient of ``values`` only."""
        if not ctx.needs_input_grad[0]:
            return None, None, None
        local, weights = ctx.saved_tensors
        p, levels = local.shape[0], local.shape[1]
        g = grad.reshape(p, levels, -1)
        out = core_scatter_rows(local, weights, g, ctx.num_rows)
        if out is not None:
            return out, None, None
        per_corner = (weights[..., None] * g[:, :, None, :]).reshape(-1, g.shape[2])
        out = g.new_zeros(ctx.num_rows, g.shape[2]).index_add_(0, local.reshape(-1), per_corner)
        return out, None, None


def grid_row_sum(values: torch.Tensor, local: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Per-level weighted sums of 8 rows of ``values``, differentiable in ``values``.

    Args:
        values: ``(U, F)`` rows.
        local: ``(P, levels, 8)`` int64 row indices in ``[0, U)``.
        weights: ``(P, levels, 8)`` weights (same dtype as ``values``; not differentiated).

    Returns:
        ``(P, levels * F)``: level ``l``'s feature of point ``p`` is ``sum_c weights[p, l, c] *
        values[local[p, l, c]]``.
    """
    if local.ndim != 3 or local.shape[2] != 8 or weights.shape != local.shape:
        raise ValueError(
            f"local, weights: expected equal (P, levels, 8) shapes, got {tuple(local.shape)}, {tuple(weights.shape)}"
        )
    if local.shape[0] == 0:
        return values.new_zeros(0, local.shape[1] * values.shape[1]) + values.sum() * 0.0
    return _GridRowSum.apply(values, local.contiguous(), weights.detach().contiguous())
