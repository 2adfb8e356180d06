"""Perception of one frame: segment (optionally on a downscaled copy), filter small masks, embed."""

from __future__ import annotations

import time
from collections.abc import Mapping

import cv2
import numpy as np

from o2vmap.perception.embedder import Embedder
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter
from o2vmap.semantic.integrate import SemanticObservation


def uses_ground_truth(model: object) -> bool:
    """Whether a segmenter or embedder needs the ground-truth instance map (the ``gt`` and ``oracle`` backends)."""
    return getattr(model, "name", "") in ("gt", "oracle")


def upscale_masks(mask_set: MaskSet, height: int, width: int) -> MaskSet:
    """Resize masks (nearest neighbour) to ``height x width``, keeping scores; masks left empty are dropped."""
    if mask_set.image_shape == (height, width):
        return mask_set
    m = len(mask_set)
    if m == 0:
        return MaskSet.empty(height, width)
    out = np.empty((m, height, width), dtype=bool)
    for start in range(0, m, 256):  # cv2 resizes at most 512 channels at once; loop over mask chunks only
        chunk = mask_set.masks[start : start + 256].transpose(1, 2, 0).astype(np.uint8)
        resized = cv2.resize(chunk, (width, height), interpolation=cv2.INTER_NEAREST)
        out[start : start + 256] = resized.reshape(height, width, -1).transpose(2, 0, 1) > 0
    keep = out.reshape(m, -1).any(axis=1)
    return MaskSet.from_masks(out[keep], mask_set.scores[keep])


def perceive(
    rgb: np.ndarray,
    segmenter: Segmenter,
    embedder: Embedder,
    *,
    instances: np.ndarray | None = None,
    classes: Mapping[int, str] | None = None,
    max_side: int = 0,
    min_mask_area: float = 0.0,
) -> SemanticObservation:
    """Masks and language features of one image.

    Args:
        rgb: uint8 ``(H, W, 3)``.
        segmenter: Segment-everything backend.
        embedder: Mask and text embedder.
        instances: Ground-truth instance map, required by the ``gt`` segmenter and the ``oracle`` embedder.
        classes: Class name per instance id, required by the ``oracle`` embedder.
        max_side: Segment a copy downscaled to this longer side (0: full size); ignored by ``gt``.
        min_mask_area: Masks under this share of the image's pixels are dropped (a segmenter's fragments; the
            ``gt`` segmenter's masks are ground truth and are all kept, however small).

    Returns:
        The observation (masks at the image's resolution).

    Raises:
        ValueError: A ground-truth backend without ``instances`` (or ``classes`` for ``oracle``).
    """
    height, width = rgb.shape[:2]
    t0 = time.perf_counter()
    if uses_ground_truth(segmenter):
        if instances is None:
            raise ValueError("instances: the gt segmenter needs the frame's ground-truth instance map")
        masks = segmenter.segment(rgb, instances=instances)  # type: ignore[call-arg]
    else:
        image = rgb
        if max_side and max(height, width) > max_side:
            scale = max_side / max(height, width)
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            image = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        masks = upscale_masks(segmenter.segment(image), height, width)
    if len(masks) and min_mask_area > 0 and not uses_ground_truth(segmenter):  # ground truth has no fragments
        masks = masks.subset(masks.areas >= min_mask_area * height * width)
    t1 = time.perf_counter()
    if len(masks) == 0:
        feats = np.zeros((0, embedder.dim), dtype=np.float32)
        conf = np.zeros(0, dtype=np.float32)
    elif uses_ground_truth(embedder):
        if instances is None or classes is None:
            raise ValueError("instances, classes: the oracle embedder needs the instance map and the class names")
        feats, conf = embedder.encode_masks(rgb, masks, instances=instances, classes=classes)  # type: ignore[call-arg]
    else:
        feats, conf = embedder.encode_masks(rgb, masks)
    t2 = time.perf_counter()
    return SemanticObservation(masks, feats, conf, seconds_segment=t1 - t0, seconds_embed=t2 - t1)
