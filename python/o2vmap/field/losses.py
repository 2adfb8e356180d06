"""Losses of the field, as functions (the paper's formulas)."""

from __future__ import annotations

import torch


def depth_loss(rendered: torch.Tensor, measured: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared depth error over rays with a valid measurement: ``1/|V| sum_{m in V} (D_m - D^_m)^2``.

    Args:
        rendered: ``(R,)`` rendered depth.
        measured: ``(R,)`` measured depth.
        valid: ``(R,)`` bool; by default measured depth that is finite and > 0.

    Returns:
        A scalar (0 when no ray is valid).
    """
    if rendered.shape != measured.shape:
        raise ValueError(f"rendered, measured: shapes differ: {tuple(rendered.shape)} vs {tuple(measured.shape)}")
    if valid is None:
        valid = torch.isfinite(measured) & (measured > 0)
    if not bool(valid.any()):
        return rendered.sum() * 0.0
    return ((rendered[valid] - measured[valid]) ** 2).mean()


def color_loss(rendered: torch.Tensor, measured: torch.Tensor) -> torch.Tensor:
    """Mean squared color error: ``1/M sum_m ||I_m - I^_m||^2`` (squared L2 over the 3 channels).

    Args:
        rendered: ``(R, 3)`` rendered color.
        measured: ``(R, 3)`` measured color in [0, 1].

    Returns:
        A scalar.
    """
    if rendered.shape != measured.shape:
        raise ValueError(f"rendered, measured: shapes differ: {tuple(rendered.shape)} vs {tuple(measured.shape)}")
    if rendered.shape[0] == 0:
        return rendered.sum() * 0.0
    return ((rendered - measured) ** 2).sum(dim=-1).mean()


def mapping_loss(
    depth: torch.Tensor,
    color: torch.Tensor,
    depth_gt: torch.Tensor,
    color_gt: torch.Tensor,
    lambda_color: float = 0.2,
) -> tuple[torch.Tensor, dict[str, float]]:
    """``L = L_depth + lambda_c * L_color`` (O2V-Mapping's mapping loss).

    Args:
        depth: ``(R,)`` rendered depth.
        color: ``(R, 3)`` rendered color.
        depth_gt: ``(R,)`` measured depth (0 / NaN = none).
        color_gt: ``(R, 3)`` measured color in [0, 1].
        lambda_color: lambda_c.

    Returns:
        ``(loss, {"depth": .., "color": .., "total": ..})``.
    """
    ld = depth_loss(depth, depth_gt)
    lc = color_loss(color, color_gt)
    total = ld + lambda_color * lc
    return total, {"depth": float(ld.detach()), "color": float(lc.detach()), "total": float(total.detach())}


def occupancy_bce(occupancy: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of occupancies against 0/1 targets (direct supervision, e.g. fitting a shape)."""
    return torch.nn.functional.binary_cross_entropy(occupancy.clamp(1e-6, 1 - 1e-6), target.to(occupancy.dtype))
