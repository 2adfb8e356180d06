"""Perception computed once per frame and shared by every evaluated method.

:class:`PerceptionCache` runs the real segmenter and embedder at most once per frame (keyed by the frame's
index) and keeps the masks and mask features. :class:`CachedSegmenter` and :class:`CachedEmbedder` are the
:class:`~o2vmap.perception.Segmenter` / :class:`~o2vmap.perception.Embedder` handed to each Mapper: they find the
frame an image belongs to by a hash of its pixels, so every method sees the identical masks and features no
matter in which order or thread it asks. They also supply what the ground-truth backends need (``gt``
segmenter: the instance map; ``oracle`` embedder: instance map and classes) from the registered frame.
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
    """A content hash of an image (shape and pixels)."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(repr((rgb.shape, str(rgb.dtype))).encode())
    digest.update(np.ascontiguousarray(rgb).data)
    return digest.digest()


def _masks_key(mask_set: MaskSet) -> bytes:
    digest = hashlib.blake2b(digest_size=16)
    digest.update(repr(mask_set.masks.shape).encode())
    digest.update(np.packbits(mask_set.masks).data)
    return digest.digest()


class PerceptionCache:
    """Masks and mask features per frame, computed on first use.

    Attributes:
        segmenter: The real segmenter.
        embedder: The real embedder.
        seconds: Time spent in the real segmenter and embedder.
        calls: Number of frames segmented.
    """

    def __init__(self, segmenter: Segmenter, embedder: Embedder, classes: Mapping[int, str]) -> None:
        """Wrap the real backends.

        Args:
            segmenter: The segmenter.
            embedder: The embedder.
            classes: Ground-truth instance id -> class name (for the ``oracle`` embedder).
        """
        self.segmenter = segmenter
        self.embedder = embedder
        self.classes = dict(classes)
        self.seconds = 0.0
        self.calls = 0
        self._frames: dict[bytes, Frame] = {}
        self._masks: dict[int, MaskSet] = {}
        self._features: dict[tuple[int, bytes], tuple[np.ndarray, np.ndarray]] = {}
        self._text: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()

    def register(self, frames: Sequence[Frame]) -> None:
        """Make frames known so that their images can be recognised."""
        for frame in frames:
            self._frames[image_key(frame.rgb)] = frame

    def frame_of(self, rgb: np.ndarray) -> Frame:
        """The registered frame whose image this is.

        Raises:
            KeyError: If the image belongs to no registered frame.
        """
        frame = self._frames.get(image_key(rgb))
        if frame is None:
            raise KeyError(f"image of shape {rgb.shape} belongs to no frame registered with the perception cache")
        return frame

    def masks(self, frame: Frame) -> MaskSet:
        """The masks of a frame (segmented on first use)."""
        with self._lock:
            if frame.index not in self._masks:
                start = time.perf_counter()
                kwargs = {"instances": frame.instances} if self.segmenter.name == "gt" else {}
                self._masks[frame.index] = self.segmenter.segment(frame.rgb, **kwargs)
                self.seconds += time.perf_counter() - start
                self.calls += 1
            return self._masks[frame.index]

    def features(self, frame: Frame, mask_set: MaskSet | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Features and confidences of a frame's masks (its cached masks when ``mask_set`` is None)."""
        masks = self.masks(frame) if mask_set is None else mask_set
        key = (frame.index, b"" if masks is self._masks.get(frame.index) else _masks_key(masks))
        with self._lock:
            if key not in self._features:
                start = time.perf_counter()
                kwargs: dict[str, object] = {}
                if self.embedder.name == "oracle":
                    kwargs = {"instances": frame.instances, "classes": self.classes}
                self._features[key] = self.embedder.encode_masks(frame.rgb, masks, **kwargs)  # type: ignore[call-arg]
                self.seconds += time.perf_counter() - start
            return self._features[key]

    def text(self, texts: Sequence[str]) -> np.ndarray:
        """Text features (computed once per string)."""
        with self._lock:
            missing = [t for t in dict.fromkeys(texts) if t not in self._text]
            if missing:
                for t, row in zip(missing, self.embedder.encode_text(missing), strict=True):
                    self._text[t] = row
            dim = self.embedder.dim
            return np.stack([self._text[t] for t in texts]) if texts else np.zeros((0, dim), dtype=np.float32)


class CachedSegmenter(Segmenter):
    """A segmenter that answers from a :class:`PerceptionCache`."""

    def __init__(self, cache: PerceptionCache) -> None:
        """Wrap a cache."""
        self.cache = cache
        self.name = cache.segmenter.name

    def segment(self, rgb: np.ndarray, *args: object, **kwargs: object) -> MaskSet:
        """The cached masks of the registered frame showing ``rgb`` (extra arguments are ignored)."""
        return self.cache.masks(self.cache.frame_of(rgb))


class CachedEmbedder(Embedder):
    """An embedder that answers from a :class:`PerceptionCache`."""

    def __init__(self, cache: PerceptionCache) -> None:
        """Wrap a cache."""
        self.cache = cache
        self.name = cache.embedder.name
        self.dim = cache.embedder.dim
        self.simulated = cache.embedder.simulated

    def encode_masks(
        self, rgb: np.ndarray, mask_set: MaskSet, *args: object, **kwargs: object
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cached features of ``mask_set`` on the registered frame showing ``rgb`` (extra arguments ignored)."""
        return self.cache.features(self.cache.frame_of(rgb), mask_set)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """Cached text features."""
        return self.cache.text(list(texts))
