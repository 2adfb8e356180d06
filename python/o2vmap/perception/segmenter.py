"""The segmenter interface and input checks shared by all backends."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from o2vmap.perception.masks import MaskSet


def check_rgb(rgb: object, name: str = "rgb") -> np.ndarray:
    """Check that an image is uint8 ``(H, W, 3)`` and non-empty.

    Args:
        rgb: The image.
        name: Argument name used in error messages.

    Returns:
        The image as a C-contiguous array.

    Raises:
        TypeError: If it is not a uint8 numpy array.
        ValueError: If its shape is not ``(H, W, 3)`` or it has no pixels.
    """
    if not isinstance(rgb, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise TypeError(f"{name} must be uint8 (H, W, 3), got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3), got {rgb.shape}")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {rgb.shape})")
    return np.ascontiguousarray(rgb)


class Segmenter(abc.ABC):
    """Turns an RGB image into a :class:`MaskSet`.

    Attributes:
        name: The backend name used by :func:`o2vmap.perception.make_segmenter`.
    """

    name: str = "segmenter"

    @abc.abstractmethod
    def segment(self, rgb: np.ndarray) -> MaskSet:
        """Segment one image.

        Args:
            rgb: uint8 ``(H, W, 3)``.

        Returns:
            The masks, scores and boxes, at the image's resolution.
        """

    def threads(self) -> dict[str, Any]:
        """Effective thread settings of the pools this backend runs on (for run summaries).

        Backends with their own pools (onnxruntime sessions) or torch models say so; the default, for
        backends that compute in the caller's thread only (numpy, scikit-image, ground truth), is ``{}``.
        """
        return {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
