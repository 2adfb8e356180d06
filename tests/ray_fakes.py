"""Perception stand-ins for the Ray executor tests: pickled by value into the actors (tests/ is not on their path)."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Sequence

import numpy as np

from o2vmap.perception.embedder import Embedder
from o2vmap.perception.gt import GroundTruthSegmenter
from o2vmap.perception.masks import MaskSet

POISON = (255, 0, 255)
"""The top-left pixel color of a frame that kills the process perceiving it (:class:`PoisonSegmenter`)."""


class SlowSegmenter(GroundTruthSegmenter):
    """Ground-truth masks after a pause (so frames are still in flight when the test acts)."""

    def __init__(self, delay: float) -> None:
        super().__init__()
        self.delay = float(delay)

    def segment(self, rgb: np.ndarray, instances: np.ndarray | None = None) -> MaskSet:
        time.sleep(self.delay)
        return super().segment(rgb, instances=instances)


class PoisonSegmenter(GroundTruthSegmenter):
    """Ground-truth masks, but a frame whose top-left pixel is :data:`POISON` kills the process (as an OOM kill)."""

    def segment(self, rgb: np.ndarray, instances: np.ndarray | None = None) -> MaskSet:
        if tuple(int(c) for c in rgb[0, 0]) == POISON:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().segment(rgb, instances=instances)


class LockedSegmenter(GroundTruthSegmenter):
    """Ground-truth masks from an object that holds a lock: it cannot be pickled, so it cannot go to an actor."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()


class ColorEmbedder(Embedder):
    """A deterministic light embedder: a mask's feature is a fixed random projection of its mean color; texts get
    the projection of a color named by their hash (no model to load, so an actor starts at once)."""

    name = "color"
    dim = 32

    def __init__(self) -> None:
        self.projection = np.random.default_rng(7).normal(size=(4, self.dim)).astype(np.float32)

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        masks = mask_set.masks.reshape(len(mask_set), -1).astype(np.float32)
        colors = masks @ rgb.reshape(-1, 3).astype(np.float32) / np.maximum(masks.sum(axis=1, keepdims=True), 1.0)
        feats = np.c_[colors / 255.0, np.ones(len(colors), np.float32)] @ self.projection
        feats /= np.linalg.norm(feats, axis=1, keepdims=True)
        return feats.astype(np.float32), np.ones(len(mask_set), np.float32)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        rows = []
        for text in texts:
            color = np.frombuffer(text.encode().ljust(3, b"x")[:3], np.uint8).astype(np.float32) / 255.0
            rows.append(np.r_[color, 1.0].astype(np.float32) @ self.projection)
        feats = np.stack(rows)
        return feats / np.linalg.norm(feats, axis=1, keepdims=True)
