"""The embedder interface, mask-crop preparation and device helpers shared by the language backends.

Importing it loads no torch (a loaded run answers text queries without it); :func:`resolve_device` imports it.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from o2vmap.perception.config import CropConfig, DeviceConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.relevancy import DEFAULT_NEGATIVES, relevancy
from o2vmap.perception.segmenter import check_rgb

if TYPE_CHECKING:
    import torch


class Embedder(abc.ABC):
    """Encodes masks of an image and text queries into one shared, unit-norm feature space.

    Attributes:
        name: Backend name (``"clip"``, ``"conse"``, ``"oracle"``).
        dim: Feature dimension D.
        simulated: True only for features made from ground truth (the ``oracle`` backend).
    """

    name: str = "embedder"
    dim: int = 0
    simulated: bool = False

    @abc.abstractmethod
    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        """Object-level features of each mask.

        Args:
            rgb: uint8 ``(H, W, 3)``.
            mask_set: Masks of ``rgb``.

        Returns:
            ``(features, confidence)``: float32 ``(M, D)`` unit-norm rows and float32 ``(M,)`` in ``[0, 1]``.
        """

    @abc.abstractmethod
    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """Features of text queries.

        Args:
            texts: T strings.

        Returns:
            float32 ``(T, D)`` unit-norm rows.
        """

    def relevancy(
        self, features: np.ndarray, queries: Sequence[str], negatives: Sequence[str] = DEFAULT_NEGATIVES
    ) -> np.ndarray:
        """LERF relevancy of features to text queries, negatives encoded by this embedder.

        Args:
            features: ``(N, D)``.
            queries: T positive phrases.
            negatives: Canonical negative phrases.

        Returns:
            float32 ``(N, T)``.
        """
        return relevancy(features, self.encode_text(queries), self.encode_text(negatives))

    def threads(self) -> dict[str, Any]:
        """Effective thread settings of the pools this backend runs on (for run summaries).

        The default: the backend's models run in torch's process-wide pool (shared with the field).
        """
        from o2vmap.perception.threads import torch_threads

        return {"torch": torch_threads()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim})"


def check_texts(texts: object) -> list[str]:
    """Check a list of query strings.

    Raises:
        TypeError: If ``texts`` is a single string or holds non-strings.
    """
    if isinstance(texts, str):
        raise TypeError("texts must be a list of strings, not a single string")
    texts = list(texts)  # type: ignore[call-overload]
    for text in texts:
        if not isinstance(text, str):
            raise TypeError(f"texts must hold strings, got {type(text).__name__}")
    return texts


def check_masks_for(rgb: object, mask_set: object) -> tuple[np.ndarray, MaskSet]:
    """Check an image and its mask set for encoding.

    Raises:
        TypeError: On a wrong image dtype or a non-MaskSet.
        ValueError: On a shape mismatch or masks without pixels (their ids are named).
    """
    rgb = check_rgb(rgb)
    if not isinstance(mask_set, MaskSet):
        raise TypeError(f"mask_set must be a MaskSet, got {type(mask_set).__name__}")
    if mask_set.image_shape != rgb.shape[:2]:
        raise ValueError(f"mask_set is for images of {mask_set.image_shape} but rgb is {rgb.shape[:2]}")
    if len(mask_set):
        empty = np.flatnonzero(mask_set.areas == 0)
        if empty.size:
            raise ValueError(f"mask_set has masks without pixels: ids {empty.tolist()[:20]}")
    return rgb, mask_set


def mask_crops(rgb: np.ndarray, mask_set: MaskSet, config: CropConfig) -> np.ndarray:
    """Square crops of each mask: padded box, background blanked outside the mask, resized.

    The padded box is made square around the box centre (side = longer box side x (1 + 2 padding)), clipped to
    the image; the crop keeps its aspect ratio and is centred on a background-coloured square.

    Args:
        rgb: uint8 ``(H, W, 3)``.
        mask_set: Masks of ``rgb`` (none empty).
        config: Crop parameters.

    Returns:
        uint8 ``(M, S, S, 3)`` with ``S = config.crop_size``.
    """
    size = config.crop_size
    out = np.empty((len(mask_set), size, size, 3), dtype=np.uint8)
    out[...] = np.asarray(config.background, dtype=np.uint8)
    height, width = rgb.shape[:2]
    background = np.asarray(config.background, dtype=np.uint8)
    for i, (x0, y0, x1, y1) in enumerate(mask_set.boxes.astype(np.int64)):  # per mask, not per pixel
        side = max(x1 - x0, y1 - y0) * (1.0 + 2.0 * config.padding)
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        bx0, by0 = max(0, int(np.floor(cx - side / 2))), max(0, int(np.floor(cy - side / 2)))
        bx1, by1 = min(width, int(np.ceil(cx + side / 2))), min(height, int(np.ceil(cy + side / 2)))
        crop = rgb[by0:by1, bx0:bx1]
        if config.blank_background:
            crop = np.where(mask_set.masks[i, by0:by1, bx0:bx1, None], crop, background)
        ch, cw = crop.shape[:2]
        scale = size / max(ch, cw)
        nh, nw = max(1, round(ch * scale)), max(1, round(cw * scale))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        resized = cv2.resize(np.ascontiguousarray(crop), (nw, nh), interpolation=interp)
        oy, ox = (size - nh) // 2, (size - nw) // 2
        out[i, oy : oy + nh, ox : ox + nw] = resized
    return out


def mask_confidence(mask_set: MaskSet) -> np.ndarray:
    """Confidence of each mask's feature: its segmenter score clipped to ``[0, 1]``."""
    return np.clip(mask_set.scores, 0.0, 1.0).astype(np.float32)


def resolve_device(config: DeviceConfig) -> tuple[torch.device, torch.dtype]:
    """Device and dtype for a model: fp16 on CUDA unless ``config.fp16`` is False, fp32 on CPU.

    Raises:
        RuntimeError: If CUDA is asked for and not available.
    """
    import torch

    device = torch.device(config.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {config.device!r} asked for but CUDA is not available")
    fp16 = config.fp16 if config.fp16 is not None else device.type == "cuda"
    if fp16 and device.type == "cpu":
        raise ValueError("fp16 is only supported on CUDA devices")
    return device, (torch.float16 if fp16 else torch.float32)


def normalise_rows(values: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero), float32."""
    values = np.asarray(values, dtype=np.float32)
    norm = np.linalg.norm(values, axis=-1, keepdims=True)
    return (values / np.where(norm > 0, norm, 1.0)).astype(np.float32)
