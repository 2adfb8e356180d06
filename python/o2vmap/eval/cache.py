"""Perception computed once per frame and shared by every evaluated method.

:class:`PerceptionCache` runs the mapper's own perception step (:func:`o2vmap.semantic.perceive.perceive`:
segmentation, optionally on a copy downscaled to ``max_side``, masks under ``min_mask_area`` of the image
dropped, then embedding) at most once per frame, keyed by the frame's index, and keeps the final masks and
features. :class:`CachedSegmenter` and :class:`CachedEmbedder` are the segmenter / embedder handed to each
Mapper (built with ``max_side=0, min_mask_area=0`` so it uses the cached masks as they are): they find the frame
an image belongs to by a hash of its pixels, so every method sees identical masks and features whatever the
order or thread it asks in. The 2D baseline reads the same cache.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np

from o2vmap.datasets import Frame
from o2vmap.perception import Embedder, MaskSet, Segmenter


def image_key(rgb: np.ndarray) -> bytes:
    """A content hash of an image (shape, dtype and pixels)."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(repr((rgb.shape, str(rgb.dtype))).encode())
    digest.update(np.ascontiguousarray(rgb).data)
    return digest.digest()


class PerceptionCache:
    """Final masks and mask features per frame, computed on first use.

    Attributes:
        segmenter: The real segmenter.
        embedder: The real embedder.
        max_side: Segment a copy downscaled to this longer side (0: full size).
        min_mask_area: Masks under this share of the image are dropped.
        seconds: Time spent in the real segmenter and embedder.
        calls: Number of frames perceived.
    """

    def __init__(
        self,
        segmenter: Segmenter,
        embedder: Embedder,
        classes: Mapping[int, str],
        *,
        max_side: int = 0,
        min_mask_area: float = 0.0,
    ) -> None:
        """Wrap the real backends.

        Args:
            segmenter: The segmenter.
            embedder: The embedder.
            classes: Ground-truth instance id -> class name (for the ``oracle`` embedder).
            max_side: See the attribute.
            min_mask_area: See the attribute.
        """
        self.segmenter = segmenter
        self.embedder = embedder
        self.classes = dict(classes)
        self.max_side = int(max_side)
        self.min_mask_area = float(min_mask_area)
        self.seconds = 0.0
        self.calls = 0
        self._frames: dict[bytes, Frame] = {}
        self._results: dict[int, tuple[MaskSet, np.ndarray, np.ndarray]] = {}
        self._text: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()

    def register(self, frames: Sequence[Frame]) -> None:
        """Make frames known so that their images can be recognised."""
        for frame in frames:
            self._frames[image_key(frame.rgb)] = frame

    def frame_of(self, rgb: np.ndarray) -> Frame:
        """The registered frame whose image this is.

        Raises:
            KeyError: If the image belongs to no registered frame (e.g. a resized copy).
        """
        frame = self._frames.get(image_key(rgb))
        if frame is None:
            raise KeyError(f"image of shape {rgb.shape} belongs to no frame registered with the perception cache")
        return frame

    def perceive(self, frame: Frame) -> tuple[MaskSet, np.ndarray, np.ndarray]:
        """``(masks, features, confidence)`` of a frame (computed on first use)."""
        with self._lock:
            if frame.index not in self._results:
                from o2vmap.semantic.perceive import perceive

                start = time.perf_counter()
                obs = perceive(
                    frame.rgb,
                    self.segmenter,
                    self.embedder,
                    instances=frame.instances,
                    classes=self.classes,
                    max_side=self.max_side,
                    min_mask_area=self.min_mask_area,
                )
                self.seconds += time.perf_counter() - start
                self.calls += 1
                self._results[frame.index] = (obs.masks, obs.features, obs.confidence)
            return self._results[frame.index]

    def masks(self, frame: Frame) -> MaskSet:
        """The final masks of a frame."""
        return self.perceive(frame)[0]

    def features(self, frame: Frame, mask_set: MaskSet | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Features and confidences of a frame's cached masks.

        Raises:
            ValueError: If ``mask_set`` is given and is not the cached mask set of the frame.
        """
        masks, features, confidence = self.perceive(frame)
        if mask_set is not None and mask_set is not masks:
            same = mask_set.masks.shape == masks.masks.shape and np.array_equal(mask_set.masks, masks.masks)
            if not same:
                raise ValueError(
                    "mask_set: not the cached masks of this frame (build the Mapper with max_side=0 and "
                    "min_mask_area=0 so it uses the cached masks as they are)"
                )
        return features, confidence

    def text(self, texts: Sequence[str]) -> np.ndarray:
        """Text features (computed once per string)."""
        with self._lock:
            missing = [t for t in dict.fromkeys(texts) if t not in self._text]
            if missing:
                for t, row in zip(missing, self.embedder.encode_text(missing), strict=True):
                    self._text[t] = row
            if not texts:
                return np.zeros((0, self.embedder.dim), dtype=np.float32)
            return np.stack([self._text[t] for t in texts])


class CachedSegmenter(Segmenter):
    """A segmenter that answers from a :class:`PerceptionCache` (same ``name`` as the real one)."""

    def __init__(self, cache: PerceptionCache) -> None:
        """Wrap a cache."""
        self.cache = cache
        self.name = cache.segmenter.name

    def segment(self, rgb: np.ndarray, *args: object, **kwargs: object) -> MaskSet:
        """The cached masks of the registered frame showing ``rgb`` (extra arguments are ignored)."""
        return self.cache.masks(self.cache.frame_of(rgb))


class CachedEmbedder(Embedder):
    """An embedder that answers from a :class:`PerceptionCache` (same ``name``, ``dim``, ``simulated``)."""

    def __init__(self, cache: PerceptionCache) -> None:
        """Wrap a cache."""
        self.cache = cache
        self.name = cache.embedder.name
        self.dim = cache.embedder.dim
        self.simulated = cache.embedder.simulated

    def encode_masks(
        self, rgb: np.ndarray, mask_set: MaskSet, *args: object, **kwargs: object
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cached features of the registered frame showing ``rgb`` (``mask_set`` must be its cached masks)."""
        return self.cache.features(self.cache.frame_of(rgb), mask_set)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """Cached text features."""
        return self.cache.text(list(texts))
