"""LERF-style relevancy of features to text queries against canonical negatives."""

from __future__ import annotations

import numpy as np

DEFAULT_NEGATIVES: tuple[str, ...] = ("object", "things", "stuff", "texture")
"""Canonical negative phrases (LERF)."""

TEMPERATURE = 10.0
"""Scale applied to cosines before the pairwise softmax."""


def relevancy(
    features: np.ndarray,
    text_features: np.ndarray,
    negative_features: np.ndarray,
    temperature: float = TEMPERATURE,
) -> np.ndarray:
    """Relevancy of each feature to each positive query.

    ``rel[i, t] = min_n softmax(temperature * [cos(f_i, q_t), cos(f_i, n)])[0]``: 0.5 means no better than the
    closest negative. Inputs are normalised here, so they need not be unit-norm (zero rows give cosine 0).

    Args:
        features: ``(N, D)`` (or ``(D,)``) features.
        text_features: ``(T, D)`` (or ``(D,)``) positive query features.
        negative_features: ``(K, D)`` negative phrase features, K >= 1.
        temperature: Softmax scale.

    Returns:
        float32 ``(N, T)``.

    Raises:
        ValueError: On mismatched dimensions or no negatives.
    """
    feats = _as_rows(features, "features")
    pos = _as_rows(text_features, "text_features")
    neg = _as_rows(negative_features, "negative_features")
    if neg.shape[0] == 0:
        raise ValueError("negative_features must hold at least one row")
    dim = feats.shape[1]
    for name, arr in (("text_features", pos), ("negative_features", neg)):
        if arr.shape[1] != dim:
            raise ValueError(f"{name} has dimension {arr.shape[1]} but features have {dim}")
    feats, pos, neg = _normalise(feats), _normalise(pos), _normalise(neg)
    cos_pos = feats @ pos.T  # (N, T)
    cos_neg = feats @ neg.T  # (N, K)
    # softmax([a, b])[0] = 1 / (1 + exp(t * (b - a)))
    diff = temperature * (cos_neg[:, None, :] - cos_pos[:, :, None])  # (N, T, K)
    rel = 1.0 / (1.0 + np.exp(diff))
    return rel.min(axis=2).astype(np.float32)


def _as_rows(values: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (N, D), got shape {arr.shape}")
    return arr


def _normalise(arr: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(arr, axis=1, keepdims=True)
    return arr / np.where(norm > 0, norm, 1.0)
