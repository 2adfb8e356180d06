"""Fast paths of the corner tables: trilinear row sums with a scatter backward, and Adam on touched rows only.

An optimisation step touches only the corners of the voxels its samples fall in (a few thousand of the map's
rows), so the trainer gathers those rows into a small leaf tensor, differentiates through it, and updates
just those rows with :class:`RowAdam` (each row its own Adam, stepped only when touched). Plain references:
``torch.nn.functional.embedding_bag`` for :func:`weighted_row_sum` and ``torch.optim.Adam`` on the same rows
for :class:`RowAdam` (see ``tests/test_field_rows.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

try:  # the core's fast paths (CPU, float32): RowAdam.step and the row sums' backward; torch code is their reference
    from o2vmap._core import row_adam_step as _core_row_adam
    from o2vmap._core import scatter_weighted_rows as _core_scatter
except ImportError:  # an extension built before they existed
    _core_row_adam = _core_scatter = None


def _group_by_row(ids: torch.Tensor, num_rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of ``ids`` (flattened) sorted by id (stable), and each row's start offset in that order."""
    flat = ids.reshape(-1)
    if flat.device.type == "cpu" and num_rows <= 65536:
        # numpy's stable sort of 16-bit keys is a radix sort: ~5x faster than torch.argsort here
        order = torch.from_numpy(np.argsort(flat.numpy().astype(np.uint16), kind="stable"))
    else:
        order = torch.argsort(flat, stable=True)
    counts = torch.bincount(flat, minlength=num_rows)
    offsets = torch.zeros(num_rows, dtype=torch.long, device=flat.device)
    offsets[1:] = torch.cumsum(counts, 0)[:-1]
    return order, offsets


def core_scatter_rows(
    local: torch.Tensor, weights: torch.Tensor, grad: torch.Tensor, num_rows: int
) -> torch.Tensor | None:
    """The backward of 8-corner weighted row sums in the core, or None where the core does not apply.

    The core's ``scatter_weighted_rows`` (one pass, parallel pieces) serves CPU float32 gradients when the
    extension has it; other devices and dtypes get None, and the caller runs its torch path (the reference).

    Args:
        local: ``(P, L, 8)`` int64 row indices in ``[0, num_rows)``.
        weights: ``(P, L, 8)`` corner weights.
        grad: ``(P, L, F)`` gradient of each point's per-level feature.
        num_rows: Rows of the result.

    Returns:
        ``(num_rows, F)`` with ``out[local[p, l, c]] += weights[p, l, c] * grad[p, l]``, or None.
    """
    if _core_scatter is None or grad.device.type != "cpu" or grad.dtype != torch.float32 or local.shape[-1] != 8:
        return None
    out = _core_scatter(local.contiguous().numpy(), weights.contiguous().numpy(), grad.contiguous().numpy(), num_rows)
    return torch.from_numpy(out)


class _WeightedRowSum(torch.autograd.Function):
    """``out[p] = sum_k weights[p, k] * table[ids[p, k]]``.

    The forward is an ``embedding_bag`` sum. The backward, for CPU float32 with 8 rows per point, is
    :func:`core_scatter_rows` (one pass adding ``weights * grad`` into each row, in parallel pieces); otherwise
    it groups the (point, corner) pairs by row (a radix sort of the ids) and sums ``weights * grad`` of each
    row's points with ``embedding_bag``, several times cheaper than ``embedding_bag``'s own backward (a
    comparison sort plus dense accumulation) or ``index_add_``.
    """

    @staticmethod
    def forward(ctx: object, table: torch.Tensor, ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Weighted sum of ``ids.shape[1]`` rows per output row."""
        ctx.save_for_backward(ids, weights)
        ctx.num_rows = table.shape[0]
        return torch.nn.functional.embedding_bag(ids, table, per_sample_weights=weights, mode="sum")

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> tuple[torch.Tensor | None, None, None]:
        """Gradient of the table only (ids and weights get none)."""
        if not ctx.needs_input_grad[0]:
            return None, None, None
        ids, weights = ctx.saved_tensors
        g = grad.contiguous()
        p = ids.shape[0]
        out = core_scatter_rows(ids.reshape(p, 1, -1), weights.reshape(p, 1, -1), g.reshape(p, 1, -1), ctx.num_rows)
        if out is not None:
            return out, None, None
        order, offsets = _group_by_row(ids, ctx.num_rows)
        out = torch.nn.functional.embedding_bag(
            order // ids.shape[1],
            g,
            offsets=offsets,
            per_sample_weights=weights.reshape(-1)[order],
            mode="sum",
        )
        return out, None, None


def weighted_row_sum(table: torch.Tensor, ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Trilinear-style weighted sums of table rows, differentiable in ``table``.

    Args:
        table: ``(N, C)`` rows.
        ids: ``(P, K)`` int64 row ids in ``[0, N)``.
        weights: ``(P, K)`` weights (same dtype as ``table``; not differentiated).

    Returns:
        ``(P, C)`` with ``out[p] = sum_k weights[p, k] * table[ids[p, k]]``.
    """
    if ids.ndim != 2 or weights.shape != ids.shape:
        raise ValueError(f"ids, weights: expected equal (P, K) shapes, got {tuple(ids.shape)}, {tuple(weights.shape)}")
    if ids.shape[0] == 0:
        return table.new_zeros(0, table.shape[1]) + table.sum() * 0.0
    return _WeightedRowSum.apply(table, ids, weights.to(table.dtype).detach())


class _SelectRows(torch.autograd.Function):
    """``x[index]`` for distinct ``index``; the backward copies the gradient into place (no accumulation)."""

    @staticmethod
    def forward(ctx: object, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """The selected rows."""
        ctx.save_for_backward(index)
        ctx.num_rows = x.shape[0]
        return x.index_select(0, index)

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> tuple[torch.Tensor | None, None]:
        """Zeros with the gradient rows copied to ``index`` (equal to ``index_select``'s scatter-add)."""
        if not ctx.needs_input_grad[0]:
            return None, None
        (index,) = ctx.saved_tensors
        out = grad.new_zeros(ctx.num_rows, *grad.shape[1:])
        return out.index_copy_(0, index, grad), None


def select_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x.index_select(0, index)`` for **distinct** ``index``, with a cheaper backward.

    ``index_select``'s backward scatter-adds the gradient (the indices could repeat); with distinct indices a
    copy into zeros gives the same gradient, several times faster on the CPU. Plain reference:
    ``x.index_select(0, index)`` (``tests/test_field_rows.py``).

    Args:
        x: ``(N, ...)`` tensor.
        index: ``(K,)`` int64 distinct row indices in ``[0, N)`` (e.g. from ``torch.nonzero``); not checked
            for repeats (a repeated index would lose all but one of its gradient rows).

    Returns:
        ``(K, ...)`` rows of ``x``.
    """
    if index.ndim != 1:
        raise ValueError(f"index: expected a 1-D tensor of row indices, got shape {tuple(index.shape)}")
    if not x.requires_grad or not torch.is_grad_enabled():
        return x.index_select(0, index)
    return _SelectRows.apply(x, index)


def touched_rows(ids: torch.Tensor, num_rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The distinct rows referenced by ``ids`` and ``ids`` renumbered into them, without sorting.

    Args:
        ids: ``(P, K)`` int64 row ids in ``[0, num_rows)``.
        num_rows: Number of rows of the table.

    Returns:
        ``(rows (U,) ascending int64, local (P, K) int64)`` with ``rows[local] == ids``.
    """
    mark = torch.zeros(num_rows, dtype=torch.bool, device=ids.device)
    mark[ids.reshape(-1)] = True
    rows = torch.nonzero(mark, as_tuple=True)[0]
    remap = torch.empty(num_rows, dtype=torch.long, device=ids.device)
    remap[rows] = torch.arange(rows.numel(), device=ids.device)
    return rows, remap.index_select(0, ids.reshape(-1)).reshape(ids.shape)


class RowAdam:
    """Adam over the rows of growable tables, updating only the rows a step touched.

    Every row is its own Adam (moments and step count): a step with gradients for rows ``R`` applies
    exactly ``torch.optim.Adam``'s update (no weight decay, no amsgrad) to those rows and leaves all other
    rows and their moments unchanged (lazy Adam: untouched rows do not coast on their momentum). New rows
    start with zero moments and step 0, so their first updates get full bias correction.
    State grows on demand to the tables' capacity.

    Example:
        >>> opt = RowAdam(lr=0.01)
        >>> table = torch.zeros(10, 4)
        >>> opt.step([table], torch.tensor([2, 5]), [torch.ones(2, 4)])
        >>> bool(table[2, 0] < 0) and bool(table[0, 0] == 0)
        True
    """

    def __init__(
        self, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, fast: bool = True
    ) -> None:
        """Set the hyper-parameters.

        Args:
            lr: Learning rate.
            betas: Adam's (beta1, beta2).
            eps: Adam's epsilon (added to the bias-corrected root of the second moment).
            fast: Step CPU float32 tables in the core (``o2vmap._core.row_adam_step``, one pass over the rows
                instead of a dozen torch index operations); False: always the torch code (the reference).
        """
        if lr <= 0:
            raise ValueError(f"lr: expected > 0, got {lr}")
        self.lr = float(lr)
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(eps)
        self.fast = bool(fast)
        self.exp_avg: list[torch.Tensor] = []
        self.exp_avg_sq: list[torch.Tensor] = []
        self.steps: torch.Tensor | None = None

    def state_dict(self) -> dict[str, Any]:
        """The optimiser state (hyper-parameters, per-row moments and step counts) for saving."""
        return {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "exp_avg": [t.clone() for t in self.exp_avg],
            "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
            "steps": None if self.steps is None else self.steps.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (moments, step counts and hyper-parameters).

        Raises:
            ValueError: When the state is malformed (missing keys or inconsistent row counts).
        """
        try:
            exp_avg, exp_avg_sq, steps = list(state["exp_avg"]), list(state["exp_avg_sq"]), state["steps"]
            lr, betas, eps = float(state["lr"]), tuple(float(b) for b in state["betas"]), float(state["eps"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"state: not a RowAdam state ({exc})") from exc
        rows = {int(t.shape[0]) for t in exp_avg + exp_avg_sq} | ({int(steps.shape[0])} if steps is not None else set())
        if len(exp_avg) != len(exp_avg_sq) or len(rows) > 1 or (steps is None) != (not exp_avg):
            raise ValueError("state: RowAdam moments and step counts disagree in count or rows")
        self.lr, self.betas, self.eps = lr, (betas[0], betas[1]), eps
        self.exp_avg, self.exp_avg_sq = [t.clone() for t in exp_avg], [t.clone() for t in exp_avg_sq]
        self.steps = None if steps is None else steps.clone()

    def _ensure(self, params: list[torch.Tensor]) -> None:
        """Allocate or zero-pad the state to the tables' current shapes."""
        n = int(params[0].shape[0])
        if not self.exp_avg:
            self.exp_avg = [torch.zeros_like(p, memory_format=torch.contiguous_format).detach() for p in params]
            self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.contiguous_format).detach() for p in params]
            self.steps = torch.zeros(n, dtype=torch.int64, device=params[0].device)
            return
        if len(params) != len(self.exp_avg):
            raise ValueError(f"params: expected {len(self.exp_avg)} tables, got {len(params)}")
        old = int(self.steps.shape[0])
        if n < old:
            raise ValueError(f"params: tables shrank from {old} to {n} rows")
        if n > old:
            for states in (self.exp_avg, self.exp_avg_sq):
                for i, s in enumerate(states):
                    states[i] = torch.cat([s, s.new_zeros(n - old, *s.shape[1:])])
            self.steps = torch.cat([self.steps, self.steps.new_zeros(n - old)])

    @torch.no_grad()
    def step(self, params: list[torch.Tensor], rows: torch.Tensor, grads: list[torch.Tensor]) -> None:
        """Apply one Adam update to ``rows`` of every table.

        Args:
            params: The tables (same number of rows each), updated in place.
            rows: ``(U,)`` distinct int64 row ids.
            grads: Per table, ``(U, C)`` gradients of those rows.
        """
        if len(params) != len(grads):
            raise ValueError(f"grads: expected one per table ({len(params)}), got {len(grads)}")
        self._ensure(params)
        if rows.numel() == 0:
            return
        for p, g in zip(params, grads, strict=True):
            if g.shape != (rows.shape[0], p.shape[1]):
                raise ValueError(f"grads: expected shape {(rows.shape[0], p.shape[1])}, got {tuple(g.shape)}")
        if self._core_step(params, rows, grads):
            return
        b1, b2 = self.betas
        step = self.steps[rows] + 1
        self.steps[rows] = step
        sf = step.to(torch.float64)
        bc1 = (1.0 - b1**sf).to(params[0].dtype)[:, None]
        bc2_sqrt = (1.0 - b2**sf).sqrt().to(params[0].dtype)[:, None]
        for p, g, m_all, v_all in zip(params, grads, self.exp_avg, self.exp_avg_sq, strict=True):
            m = m_all[rows].lerp_(g, 1.0 - b1)
            v = v_all[rows].mul_(b2).addcmul_(g, g, value=1.0 - b2)
            m_all[rows] = m
            v_all[rows] = v
            denom = (v.sqrt() / bc2_sqrt).add_(self.eps)
            p[rows] = p[rows] - self.lr / bc1 * m / denom

    def _core_step(self, params: list[torch.Tensor], rows: torch.Tensor, grads: list[torch.Tensor]) -> bool:
        """Run the step in the core when every tensor is a CPU float32 one; False when it cannot."""
        tensors = [*params, *grads, *self.exp_avg, *self.exp_avg_sq]
        if not self.fast or _core_row_adam is None or rows.device.type != "cpu":
            return False
        if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
            return False
        if any(not t.is_contiguous() for t in [*params, *self.exp_avg, *self.exp_avg_sq, self.steps]):
            return False
        rows_np = np.ascontiguousarray(rows.to(torch.int64).numpy())
        b1, b2 = self.betas
        for i, (p, g, m, v) in enumerate(zip(params, grads, self.exp_avg, self.exp_avg_sq, strict=True)):
            _core_row_adam(
                p.detach().numpy(),
                m.numpy(),
                v.numpy(),
                self.steps.numpy(),
                rows_np,
                np.ascontiguousarray(g.detach().numpy()),
                self.lr,
                b1,
                b2,
                self.eps,
                i == 0,
            )
        return True
