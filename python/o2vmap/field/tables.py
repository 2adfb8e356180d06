"""Growable per-corner feature tables indexed by the core's stable corner ids, Adam state carried over."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from o2vmap.field.config import TableConfig
from o2vmap.field.rows import touched_rows, weighted_row_sum

_ROW_SEED_STRIDE = 1_000_003


def _init_rows(start: int, stop: int, dim: int, std: float, seed: int) -> torch.Tensor:
    """Deterministic initial values of rows ``start..stop``, independent of the growth path.

    Rows are drawn in doubling blocks ``[0, c0), [c0, 2 c0), [2 c0, 4 c0), ...`` (``start`` and ``stop``
    are block
    bounds), each from a generator seeded by the seed and the block start.
    """
    blocks = []
    a = start
    while a < stop:
        b = stop if a == 0 else min(stop, 2 * a)
        gen = torch.Generator().manual_seed(seed * _ROW_SEED_STRIDE + a)
        blocks.append(torch.randn(b - a, dim, generator=gen) * std)
        a = b
    return torch.cat(blocks) if blocks else torch.zeros(0, dim)


class CornerTables(torch.nn.Module):
    """Geometry and color feature tables, one row per corner id, grown in doubling capacity blocks.

    Rows beyond the map's current corner count exist (capacity) but are never indexed. Growing replaces the
    two
    parameters by larger ones holding the same leading rows; :meth:`grow` also carries the Adam moments of an
    optimizer over to the new parameters, so existing rows keep their optimisation state.

    Attributes:
        geometry: ``(capacity, feature_dim)`` parameter phi_d.
        color: ``(capacity, feature_dim)`` parameter phi_c.
    """

    def __init__(self, config: TableConfig, device: torch.device | str = "cpu", seed: int = 0) -> None:
        """Create tables with ``config.initial_capacity`` rows.

        Args:
            config: Table settings.
            device: Torch device of the tables.
            seed: Seed of the row initialisation.
        """
        super().__init__()
        if config.feature_dim <= 0:
            raise ValueError(f"config.feature_dim: expected > 0, got {config.feature_dim}")
        if config.initial_capacity <= 0:
            raise ValueError(f"config.initial_capacity: expected > 0, got {config.initial_capacity}")
        self.config = config
        self.seed = seed
        cap = config.initial_capacity
        d = config.feature_dim
        self.geometry = torch.nn.Parameter(_init_rows(0, cap, d, config.init_std, 2 * seed).to(device))
        self.color = torch.nn.Parameter(_init_rows(0, cap, d, config.init_std, 2 * seed + 1).to(device))

    @property
    def capacity(self) -> int:
        """Number of rows currently allocated."""
        return int(self.geometry.shape[0])

    @property
    def feature_dim(self) -> int:
        """Length of each feature."""
        return int(self.geometry.shape[1])

    def grow(self, num_rows: int, optimizer: torch.optim.Optimizer | None = None) -> bool:
        """Make room for ``num_rows`` rows (doubling capacity), keeping rows and the optimizer's Adam state.

        Args:
            num_rows: Rows needed (the map's corner count).
            optimizer: An optimizer holding :attr:`geometry` / :attr:`color`; its parameter references and
                per-parameter state (``exp_avg``, ``exp_avg_sq``, ... padded with zeros) move to the new
                tensors.

        Returns:
            True when the tables grew.
        """
        if num_rows < 0:
            raise ValueError(f"num_rows: expected >= 0, got {num_rows}")
        old_cap = self.capacity
        if num_rows <= old_cap:
            return False
        new_cap = old_cap
        while new_cap < num_rows:
            new_cap *= 2
        for name, salt in (("geometry", 0), ("color", 1)):
            old: torch.nn.Parameter = getattr(self, name)
            extra = _init_rows(old_cap, new_cap, self.feature_dim, self.config.init_std, 2 * self.seed + salt)
            new = torch.nn.Parameter(torch.cat([old.detach(), extra.to(old.device, old.dtype)], dim=0))
            if optimizer is not None:
                _move_param_state(optimizer, old, new)
            setattr(self, name, new)
        return True

    def interpolate(self, corner_ids: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear features of points from their 8 corners.

        Args:
            corner_ids: ``(P, 8)`` int64 corner ids (rows of invalid points may hold -1; give them weight 0).
            weights: ``(P, 8)`` trilinear weights.

        Returns:
            ``(phi_d (P, feature_dim), phi_c (P, feature_dim))``.
        """
        ids = corner_ids.clamp_min(0)
        if ids.numel() and int(ids.max()) >= self.capacity:
            raise ValueError(
                f"corner_ids: id {int(ids.max())} is beyond the table capacity {self.capacity}  (call grow first)"
            )
        w = weights.to(self.geometry.dtype)
        # weighted sums of 8 rows without materialising (P, 8, C); the backward scatters (no sort)
        return weighted_row_sum(self.geometry, ids, w), weighted_row_sum(self.color, ids, w)

    def gather(self, corner_ids: torch.Tensor) -> TableRows:
        """Copy the rows that ``corner_ids`` touch into a small leaf tensor, for a row-subset optimiser step.

        Args:
            corner_ids: ``(P, 8)`` int64 corner ids (all valid).

        Returns:
            The touched rows, the ids renumbered into them and a ``(U, 2 feature_dim)`` leaf
            ``[phi_d | phi_c]`` that requires grad.
        """
        ids = corner_ids.clamp_min(0)
        if ids.numel() and int(ids.max()) >= self.capacity:
            raise ValueError(
                f"corner_ids: id {int(ids.max())} is beyond the table capacity {self.capacity}  (call grow first)"
            )
        rows, local = touched_rows(ids, self.capacity)
        geo, col = self.geometry.detach().index_select(0, rows), self.color.detach().index_select(0, rows)
        leaf = torch.cat([geo, col], dim=1).requires_grad_(True)
        return TableRows(rows, local, leaf)

    def interpolate_rows(self, table_rows: TableRows, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Like :meth:`interpolate`, from gathered rows (gradients land in ``table_rows.values``).

        Args:
            table_rows: From :meth:`gather` on the same corner ids.
            weights: ``(P, 8)`` trilinear weights.

        Returns:
            ``(phi_d (P, feature_dim), phi_c (P, feature_dim))``.
        """
        out = weighted_row_sum(table_rows.values, table_rows.local, weights.to(table_rows.values.dtype))
        return out[:, : self.feature_dim], out[:, self.feature_dim :]


@dataclass
class TableRows:
    """Rows of the tables gathered for one optimisation step."""

    rows: torch.Tensor
    """``(U,)`` ascending int64 row ids."""
    local: torch.Tensor
    """``(P, 8)`` the points' corner ids renumbered into ``rows``."""
    values: torch.Tensor
    """``(U, 2 feature_dim)`` leaf copy ``[phi_d | phi_c]`` of those rows (requires grad)."""

    def grad(self) -> torch.Tensor:
        """The gradient of :attr:`values` after backward (zeros when nothing reached them)."""
        g = self.values.grad
        return torch.zeros_like(self.values) if g is None else g

    def grads(self, feature_dim: int) -> list[torch.Tensor]:
        """``[d phi_d, d phi_c]`` of the rows after backward (zeros when nothing reached them)."""
        g = self.grad()
        return [g[:, :feature_dim], g[:, feature_dim:]]


def _move_param_state(optimizer: torch.optim.Optimizer, old: torch.Tensor, new: torch.Tensor) -> None:
    """Point ``optimizer`` at ``new`` instead of ``old``, padding row-shaped state tensors with zeros."""
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            if p is old:
                group["params"][i] = new
    state = optimizer.state.pop(old, None)
    if state is None:
        return
    moved = {}
    for key, value in state.items():
        if torch.is_tensor(value) and value.shape == old.shape:
            pad = torch.zeros(new.shape[0] - old.shape[0], *old.shape[1:], dtype=value.dtype, device=value.device)
            moved[key] = torch.cat([value, pad], dim=0)
        else:
            moved[key] = value
    optimizer.state[new] = moved
