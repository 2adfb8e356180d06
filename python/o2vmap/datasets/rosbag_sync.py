"""Time pairing of two message streams: each color image with the depth image nearest in stamp, within a tolerance."""

from __future__ import annotations

import numpy as np

from o2vmap.datasets.tum import nearest

DEFAULT_SYNC_TOLERANCE = 0.02
"""Largest color-depth stamp difference (seconds) of a pair by default: 20 ms, less than a frame at 30 Hz."""


def check_tolerance(tolerance: float) -> float:
    """``tolerance`` as a float (ValueError naming ``sync_tolerance`` unless finite and >= 0)."""
    try:
        value = float(tolerance)
    except (TypeError, ValueError):
        raise ValueError(f"sync_tolerance: expected seconds >= 0, got {tolerance!r}") from None
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"sync_tolerance: expected seconds >= 0, got {tolerance!r}")
    return value


def pair_nearest(query_ns: np.ndarray, reference_ns: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp, the reference stamp nearest to it, when within ``tolerance``.

    Args:
        query_ns: int64 ``(N,)`` stamps (ns), e.g. of the color images.
        reference_ns: int64 ``(M,)`` stamps (ns), e.g. of the depth images (any order).
        tolerance: Seconds.

    Returns:
        ``(positions into reference_ns, -1 where none is within tolerance; |differences| in seconds)``.

    Example:
        >>> pos, dt = pair_nearest(np.array([0, 100_000_000]), np.array([5_000_000, 300_000_000]), 0.02)
        >>> pos.tolist(), [round(x, 3) for x in dt]
        ([0, -1], [0.005, 0.1])
    """
    query = np.asarray(query_ns, np.int64).reshape(-1)
    reference = np.asarray(reference_ns, np.int64).reshape(-1)
    if reference.size == 0:
        return np.full(query.size, -1, np.int64), np.full(query.size, np.inf)
    # integer nanoseconds relative to the first stamp keep float64 exact for differences
    origin = int(min(query.min(initial=reference[0]), reference.min()))
    pos, diff = nearest((query - origin).astype(np.float64), (reference - origin).astype(np.float64))
    seconds = diff / 1e9
    return np.where(seconds <= tolerance + 1e-12, pos, -1).astype(np.int64), seconds
