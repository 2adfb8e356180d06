"""Mask sets and the per-pixel label maps of the three O2V scales.

A :class:`MaskSet` is what every segmenter returns: ``masks`` bool ``(M, H, W)``, ``scores`` float32 ``(M,)``
and ``boxes`` int32 ``(M, 4)`` as ``x0, y0, x1, y1`` in pixel-edge coordinates (``x1``/``y1`` exclusive, so
``mask[y0:y1, x0:x1]`` holds every pixel of the mask). Mask ids everywhere (label maps, feature rows) are
indices into this set, in its own order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_MIN_AREA = 100
"""Masks with fewer pixels than this are left out of label maps by default."""


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes of boolean masks.

    Args:
        masks: Boolean ``(M, H, W)``.

    Returns:
        int32 ``(M, 4)`` boxes ``x0, y0, x1, y1`` with exclusive ``x1, y1``; all zeros for an empty mask.
    """
    masks = np.asarray(masks, dtype=bool)
    count, _, _ = masks.shape
    rows = masks.any(axis=2)  # (M, H)
    cols = masks.any(axis=1)  # (M, W)
    boxes = np.zeros((count, 4), dtype=np.int32)
    nonempty = rows.any(axis=1)
    if not nonempty.any():
        return boxes
    r, c = rows[nonempty], cols[nonempty]
    boxes[nonempty, 0] = c.argmax(axis=1)
    boxes[nonempty, 1] = r.argmax(axis=1)
    boxes[nonempty, 2] = c.shape[1] - c[:, ::-1].argmax(axis=1)
    boxes[nonempty, 3] = r.shape[1] - r[:, ::-1].argmax(axis=1)
    return boxes


@dataclass(frozen=True)
class MaskSet:
    """Masks of one image with a quality score and a box each.

    Build one with :meth:`from_masks` (validates and computes boxes) or :meth:`empty`.

    Attributes:
        masks: Boolean ``(M, H, W)``.
        scores: float32 ``(M,)``; higher is better (e.g. SAM predicted IoU x stability score).
        boxes: int32 ``(M, 4)`` ``x0, y0, x1, y1``, ``x1``/``y1`` exclusive.
    """

    masks: np.ndarray
    scores: np.ndarray
    boxes: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.masks, np.ndarray) or self.masks.dtype != np.bool_ or self.masks.ndim != 3:
            raise TypeError(f"masks must be a bool numpy array (M, H, W), got {_describe(self.masks)}")
        count = self.masks.shape[0]
        if not isinstance(self.scores, np.ndarray) or self.scores.dtype != np.float32 or self.scores.shape != (count,):
            raise TypeError(f"scores must be float32 ({count},), got {_describe(self.scores)}")
        if not isinstance(self.boxes, np.ndarray) or self.boxes.shape != (count, 4):
            raise TypeError(f"boxes must be a numpy array ({count}, 4), got {_describe(self.boxes)}")

    @classmethod
    def from_masks(cls, masks: np.ndarray, scores: np.ndarray | None = None) -> MaskSet:
        """Validate masks and scores and compute the boxes.

        Args:
            masks: ``(M, H, W)`` array; any dtype, nonzero means inside.
            scores: ``(M,)`` scores; all ones when None.

        Returns:
            The mask set.

        Raises:
            ValueError: If ``masks`` is not 3-D or ``scores`` does not have one value per mask.
        """
        masks = np.asarray(masks)
        if masks.ndim != 3:
            raise ValueError(f"masks must be (M, H, W), got shape {masks.shape}")
        masks = masks.astype(bool, copy=False)
        if scores is None:
            scores = np.ones(masks.shape[0], dtype=np.float32)
        scores = np.asarray(scores, dtype=np.float32).reshape(-1)
        if scores.shape[0] != masks.shape[0]:
            raise ValueError(f"scores must have one value per mask ({masks.shape[0]}), got {scores.shape[0]}")
        if not np.all(np.isfinite(scores)):
            raise ValueError("scores must be finite")
        return cls(np.ascontiguousarray(masks), scores, masks_to_boxes(masks))

    @classmethod
    def empty(cls, height: int, width: int) -> MaskSet:
        """A set with no masks for an image of the given size."""
        return cls(
            np.zeros((0, height, width), dtype=bool),
            np.zeros(0, dtype=np.float32),
            np.zeros((0, 4), dtype=np.int32),
        )

    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @property
    def image_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the image the masks belong to."""
        return int(self.masks.shape[1]), int(self.masks.shape[2])

    @property
    def areas(self) -> np.ndarray:
        """Pixel count of each mask, int64 ``(M,)``."""
        return self.masks.reshape(len(self), -1).sum(axis=1)

    def subset(self, keep: np.ndarray) -> MaskSet:
        """The masks selected by a boolean ``(M,)`` array or an index array, in that order."""
        keep = np.asarray(keep)
        return MaskSet(self.masks[keep], self.scores[keep], self.boxes[keep])


def to_label_maps(mask_set: MaskSet, num_scales: int = 3, min_area: int = DEFAULT_MIN_AREA) -> np.ndarray:
    """Per-pixel ids of the top masks by score: the O2V scales.

    For every pixel, ``labels[k, y, x]`` is the id (index in ``mask_set``) of the ``k``-th best-scoring mask
    that covers it, best first; ``-1`` where fewer than ``k + 1`` masks cover it. Masks with fewer than
    ``min_area`` pixels are left out. Ties in score keep the mask set's order.

    Args:
        mask_set: The masks of one image.
        num_scales: Number of label maps (the paper uses 3).
        min_area: Smallest mask area, in pixels, that is kept.

    Returns:
        int32 ``(num_scales, H, W)``.

    Raises:
        TypeError: If ``mask_set`` is not a :class:`MaskSet`.
        ValueError: If ``num_scales`` < 1 or ``min_area`` < 0.
    """
    if not isinstance(mask_set, MaskSet):
        raise TypeError(f"mask_set must be a MaskSet, got {type(mask_set).__name__}")
    if num_scales < 1:
        raise ValueError(f"num_scales must be >= 1, got {num_scales}")
    if min_area < 0:
        raise ValueError(f"min_area must be >= 0, got {min_area}")
    height, width = mask_set.image_shape
    labels = np.full((num_scales, height * width), -1, dtype=np.int32)
    if len(mask_set) == 0:
        return labels.reshape(num_scales, height, width)
    count = np.zeros(height * width, dtype=np.int32)
    areas = mask_set.areas
    order = np.argsort(-mask_set.scores, kind="stable")
    flat = mask_set.masks.reshape(len(mask_set), -1)
    for mask_id in order:  # loop over masks, vectorised over pixels
        if areas[mask_id] < max(min_area, 1):
            continue
        pixels = np.flatnonzero(flat[mask_id])
        pixels = pixels[count[pixels] < num_scales]
        labels[count[pixels], pixels] = mask_id
        count[pixels] += 1
    return labels.reshape(num_scales, height, width)


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__
