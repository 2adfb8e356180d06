"""Ground-truth instance masks as a segmenter (for ablations only)."""

from __future__ import annotations

import numpy as np

from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter, check_rgb


def check_instance_map(instances: object, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Check a ground-truth instance map: integer ``(H, W)``, 0 = no instance.

    Args:
        instances: The map.
        shape: Expected ``(H, W)``, or None.

    Returns:
        The map as int64.

    Raises:
        TypeError: If it is not an integer numpy array.
        ValueError: If it is not 2-D or does not match ``shape``.
    """
    if not isinstance(instances, np.ndarray) or not np.issubdtype(instances.dtype, np.integer):
        got = getattr(instances, "dtype", type(instances).__name__)
        raise TypeError(f"instances must be an integer numpy array (H, W), got {got}")
    if instances.ndim != 2:
        raise ValueError(f"instances must have shape (H, W), got {instances.shape}")
    if shape is not None and instances.shape != tuple(shape):
        raise ValueError(f"instances has shape {instances.shape} but the image is {tuple(shape)}")
    return instances.astype(np.int64, copy=False)


class GroundTruthSegmenter(Segmenter):
    """One mask per ground-truth instance id (> 0) of the instance map given with each image.

    Every mask has score 1.0. The instance ids of the masks are in :attr:`last_instance_ids` after each call.
    """

    name = "gt"

    def __init__(self) -> None:
        """Create the segmenter."""
        self.last_instance_ids = np.zeros(0, dtype=np.int64)

    def segment(self, rgb: np.ndarray, instances: np.ndarray | None = None) -> MaskSet:
        """Masks of the ground-truth instances.

        Args:
            rgb: uint8 ``(H, W, 3)`` (only its shape is used).
            instances: Integer ``(H, W)`` instance map, 0 = none; required.

        Returns:
            One mask per instance id present, in increasing id order.

        Raises:
            ValueError: If ``instances`` is missing or does not match ``rgb``.
        """
        rgb = check_rgb(rgb)
        if instances is None:
            raise ValueError("the gt segmenter needs the ground-truth instance map: segment(rgb, instances=...)")
        instances = check_instance_map(instances, rgb.shape[:2])
        ids = np.unique(instances)
        ids = ids[ids > 0]
        self.last_instance_ids = ids
        if ids.size == 0:
            return MaskSet.empty(*rgb.shape[:2])
        return MaskSet.from_masks(instances[None] == ids[:, None, None])
