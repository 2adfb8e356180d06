"""Numpy reference of leaf text relevance: ``VoxelMap.text_scores`` and ``VoxelMap.relevance``.

See ``relevance.rs`` in the core. Inputs are the fused leaf features as returned by
``VoxelMap.fused_features()`` (or computed from raw queues with :func:`fused_from_queues`). Unobserved (leaf,
scale) pairs get cosine ``-inf``; a leaf with no observed scale gets relevancy 0 and best scale -1.
"""

from __future__ import annotations

import numpy as np


def fused_from_queues(rows: np.ndarray, weights: np.ndarray, lens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fused features ``normalise(sum_q K_q M_q)`` of queues.

    Args:
        rows: ``(B, Q, D)`` stored queue rows.
        weights: ``(B, Q)`` entry weights.
        lens: ``(B,)`` entries in use.

    Returns:
        ``(features (B, D) unit or zero, observed (B,) bool)``.
    """
    used = np.arange(rows.shape[1])[None] < lens[:, None]
    v = np.einsum("bq,bqd->bd", np.where(used, weights, 0).astype(np.float32), rows.astype(np.float32))
    n = np.linalg.norm(v, axis=1)
    ok = n > 0
    out = np.zeros_like(v)
    out[ok] = v[ok] / n[ok, None]
    return out, ok


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def text_scores(fused: np.ndarray, observed: np.ndarray, text: np.ndarray) -> np.ndarray:
    """Cosines ``(T, L, S)`` of the (normalised) text features against fused leaf features ``(L, S, D)``.

    Args:
        fused: ``(L, S, D)`` unit fused features.
        observed: ``(L, S)`` whether each (leaf, scale) has data.
        text: ``(T, D)`` text features (any length; normalised here).

    Returns:
        ``(T, L, S)`` float32 cosines, ``-inf`` where unobserved.
    """
    cos = np.einsum("td,lsd->tls", _unit(text), fused.astype(np.float32))
    return np.where(observed[None], cos, -np.inf).astype(np.float32)


def lerf(cos_text: np.ndarray, cos_negatives: np.ndarray) -> np.ndarray:
    """LERF relevancy ``min_j exp(10 c) / (exp(10 c) + exp(10 c_j))`` in float64.

    Args:
        cos_text: ``(...)`` cosines ``c`` with the text feature.
        cos_negatives: ``(Nn, ...)`` cosines ``c_j`` with each canonical negative (same trailing shape).

    Returns:
        ``(...)`` float64 relevancy (cosines lie in [-1, 1], so the exponentials cannot overflow).
    """
    ep = np.exp(10 * np.asarray(cos_text, np.float64))[None]
    en = np.exp(10 * np.asarray(cos_negatives, np.float64))
    return (ep / (ep + en)).min(axis=0)


def relevance(
    fused: np.ndarray, observed: np.ndarray, text: np.ndarray, negatives: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """LERF relevancy at each leaf's best scale.

    ``rel = min_j exp(10 c) / (exp(10 c) + exp(10 c_j))`` with ``c`` the text cosine and ``c_j`` the cosine of
    canonical negative ``j`` (cosines lie in [-1, 1], so the exponentials cannot overflow), maximised over
    observed scales (lowest scale on ties).

    Args:
        fused: ``(L, S, D)`` unit fused features.
        observed: ``(L, S)`` whether each (leaf, scale) has data.
        text: ``(T, D)`` text features.
        negatives: ``(Nn, D)`` canonical negative features.

    Returns:
        ``(relevancy (T, L) float32, best_scale (T, L) int64)``; 0 and -1 where no scale is observed.
    """
    f = fused.astype(np.float64)
    c = np.einsum("td,lsd->tls", _unit(text).astype(np.float64), f)
    cn = np.einsum("nd,lsd->nls", _unit(negatives).astype(np.float64), f)
    rel = np.stack([lerf(c[t], cn) for t in range(c.shape[0])]) if c.shape[0] else np.zeros(c.shape)  # (T, L, S)
    rel = np.where(observed[None], rel, -1.0)
    best = np.argmax(rel, axis=2)
    score = np.take_along_axis(rel, best[..., None], axis=2)[..., 0]
    none = ~observed.any(axis=1)[None]
    return np.where(none, 0.0, score).astype(np.float32), np.where(none, -1, best).astype(np.int64)
