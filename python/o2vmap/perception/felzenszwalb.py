"""scikit-image Felzenszwalb graph segmentation: the no-weights fallback segmenter."""

from __future__ import annotations

import cv2
import numpy as np
from skimage.segmentation import felzenszwalb

from o2vmap.perception.config import FelzenszwalbConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter, check_rgb


def labels_to_mask_set(labels: np.ndarray, scores: np.ndarray | None = None) -> MaskSet:
    """One mask per distinct non-negative label of a label image.

    Args:
        labels: Integer ``(H, W)``; negative values mean no segment.
        scores: Score per distinct label in sorted label order; all ones when None.

    Returns:
        The mask set, masks in increasing label order.
    """
    ids = np.unique(labels)
    ids = ids[ids >= 0]
    masks = labels[None, :, :] == ids[:, None, None]
    return MaskSet.from_masks(masks, scores)


class FelzenszwalbSegmenter(Segmenter):
    """Graph-based segmentation into disjoint regions (one scale only: every pixel has one mask).

    The score of a segment is 1.0 (the method has no quality estimate); label maps from it therefore hold one
    id per pixel in scale 0 and -1 in the other scales.
    """

    name = "felzenszwalb"

    def __init__(self, config: FelzenszwalbConfig | None = None) -> None:
        """Create the segmenter.

        Args:
            config: Segmentation parameters.
        """
        self.config = config or FelzenszwalbConfig()

    def segment(self, rgb: np.ndarray) -> MaskSet:
        """Segment one image; see :meth:`Segmenter.segment`."""
        rgb = check_rgb(rgb)
        height, width = rgb.shape[:2]
        cfg = self.config
        factor = 1.0
        if cfg.max_side and max(height, width) > cfg.max_side:
            factor = cfg.max_side / max(height, width)
        small = rgb
        if factor < 1.0:
            size = (max(1, round(width * factor)), max(1, round(height * factor)))
            small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        min_size = max(1, int(cfg.min_size * factor * factor))
        labels = felzenszwalb(small, scale=cfg.scale, sigma=cfg.sigma, min_size=min_size)
        if factor < 1.0:
            labels = cv2.resize(labels.astype(np.int32), (width, height), interpolation=cv2.INTER_NEAREST)
        return labels_to_mask_set(labels.astype(np.int64))
