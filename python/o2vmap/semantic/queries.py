"""Text queries against the map: instances from the retrieval map, relevance per leaf voxel."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.perception.embedder import Embedder


@dataclass(frozen=True)
class InstanceHit:
    """One instance answering a text query."""

    id: int
    """Instance id in the retrieval map (stable)."""
    score: float
    """Cosine of the instance's fused feature with the text feature (the ranking key)."""
    centroid: np.ndarray
    """float32 ``(3,)`` world centroid (meters)."""
    extent_min: np.ndarray
    """float32 ``(3,)`` lower corner of the instance's robust box."""
    extent_max: np.ndarray
    """float32 ``(3,)`` upper corner."""
    relevancy: float = float("nan")
    """LERF relevancy of the instance feature against the canonical negatives (0.5 = no better than them)."""

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        return {
            "id": self.id,
            "score": self.score,
            "relevancy": self.relevancy,
            "centroid": [float(x) for x in self.centroid],
            "extent_min": [float(x) for x in self.extent_min],
            "extent_max": [float(x) for x in self.extent_max],
        }


class TextEncoder:
    """Text features of an embedder, cached per phrase, plus the negatives' features. Thread-safe."""

    def __init__(self, embedder: Embedder, negatives: Sequence[str]) -> None:
        """Encode the negatives once.

        Args:
            embedder: The embedder whose text space the map's features live in.
            negatives: Canonical negative phrases (at least one).
        """
        if not negatives:
            raise ValueError("negatives: expected at least one negative phrase")
        self.embedder = embedder
        self._cache: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self.negatives = tuple(negatives)
        self.negative_features = self.encode_many(self.negatives)

    def encode(self, text: str) -> np.ndarray:
        """float32 ``(D,)`` unit-norm feature of one phrase.

        Raises:
            TypeError: ``text`` is not a string.
            ValueError: ``text`` is empty.
        """
        if not isinstance(text, str):
            raise TypeError(f"text: expected a string, got {type(text).__name__}")
        if not text.strip():
            raise ValueError("text: expected a non-empty query")
        return self.encode_many([text])[0]

    def encode_many(self, texts: Sequence[str]) -> np.ndarray:
        """float32 ``(T, D)`` features of several phrases (cached)."""
        with self._lock:
            missing = [t for t in dict.fromkeys(texts) if t not in self._cache]
            if missing:
                feats = np.asarray(self.embedder.encode_text(missing), dtype=np.float32)
                for t, f in zip(missing, feats, strict=True):
                    self._cache[t] = np.ascontiguousarray(f)
            return np.stack([self._cache[t] for t in texts]) if texts else np.zeros((0, self.embedder.dim), np.float32)


def query_instances(
    voxel_map: Any, text_feature: np.ndarray, negative_features: np.ndarray, top_k: int = 5
) -> list[InstanceHit]:
    """Instances of the retrieval map ranked by cosine with a text feature, with their LERF relevancy.

    One core call scores every instance, keeps the top ``top_k`` and computes their relevancy against the
    negatives (``VoxelMap.query_instances``); the instance table never leaves the core.

    Args:
        voxel_map: The core map.
        text_feature: float32 ``(D,)``.
        negative_features: float32 ``(Nn, D)`` for the reported relevancy.
        top_k: Number of hits, >= 1 (fewer when the map has fewer instances).

    Returns:
        The hits, best first.

    Raises:
        ValueError: ``top_k`` < 1.
    """
    if int(top_k) < 1:
        raise ValueError(f"top_k: expected >= 1, got {top_k}")
    if voxel_map.num_instances == 0:
        return []
    text = np.ascontiguousarray(np.asarray(text_feature, dtype=np.float32).reshape(1, -1))
    negatives = np.ascontiguousarray(negative_features, dtype=np.float32)
    ids, scores, centroids, minima, maxima, relevancy = voxel_map.query_instances(text, int(top_k), negatives)
    keep = ids[0] >= 0
    columns = (ids[0], scores[0], centroids[0], minima[0], maxima[0], relevancy[0])
    rows = zip(*(column[keep] for column in columns), strict=True)
    return [
        InstanceHit(int(i), float(score), centroid.copy(), low.copy(), high.copy(), float(rel))
        for i, score, centroid, low, high, rel in rows
    ]


def leaf_relevance(
    voxel_map: Any, text_feature: np.ndarray, negative_features: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relevancy of every leaf at its best scale, with which leaves were ever observed.

    Returns:
        ``(leaf_ids (L,) int64, relevancy (L,) float32 (0 where unobserved), observed (L,) bool)``.
    """
    text = np.ascontiguousarray(np.asarray(text_feature, dtype=np.float32).reshape(1, -1))
    neg = np.ascontiguousarray(negative_features, dtype=np.float32)
    leaf_ids, rel, best = voxel_map.relevance(text, neg)
    return leaf_ids, rel[0], best[0] >= 0


def voxel_relevance(
    voxel_map: Any, text_feature: np.ndarray, negative_features: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-leaf relevance of a text feature.

    Returns:
        ``(leaf_ids (L,) int64, relevancy (L,) float32, centers (L, 3) float32)`` over all current leaves;
        relevancy is 0 for leaves that never received a language observation.
    """
    leaf_ids, rel, _ = leaf_relevance(voxel_map, text_feature, negative_features)
    centers = voxel_map.nodes()[0][leaf_ids] if leaf_ids.size else np.zeros((0, 3), np.float32)
    return leaf_ids, rel, centers
