"""Small deterministic perception stand-ins for the mapper tests (no model weights)."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

from o2vmap.perception.embedder import Embedder
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter


def text_vector(text: str, dim: int) -> np.ndarray:
    """A unit vector derived from a string's hash (the same text gives the same vector)."""
    seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
    v = np.random.default_rng(seed).normal(size=dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


class FixedSegmenter(Segmenter):
    """Returns the masks it was given, whatever the image."""

    name = "fixed"

    def __init__(self, masks: np.ndarray) -> None:
        self.mask_set = MaskSet.from_masks(masks)

    def segment(self, rgb: np.ndarray) -> MaskSet:
        return self.mask_set


class TableEmbedder(Embedder):
    """Mask i gets the text vector of ``labels[i]``; texts get their hash vectors."""

    name = "table"

    def __init__(self, labels: Sequence[str], dim: int = 16) -> None:
        self.labels = list(labels)
        self.dim = dim

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        feats = np.stack([text_vector(self.labels[i], self.dim) for i in range(len(mask_set))])
        return feats, np.ones(len(mask_set), np.float32)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        return np.stack([text_vector(t, self.dim) for t in texts])


class ShuffledEmbedder(Embedder):
    """Wraps an embedder and gives every mask another mask's feature (rolled by one: no mask keeps its own)."""

    def __init__(self, inner: Embedder) -> None:
        self.inner = inner
        self.name = inner.name
        self.dim = inner.dim
        self.simulated = inner.simulated

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet, **kwargs: object) -> tuple[np.ndarray, np.ndarray]:
        feats, conf = self.inner.encode_masks(rgb, mask_set, **kwargs)  # type: ignore[call-arg]
        return np.roll(feats, 1, axis=0), conf

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        return self.inner.encode_text(texts)
