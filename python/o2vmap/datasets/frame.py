"""The one frame type the pipeline consumes, whatever the source."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2vmap.datasets.intrinsics import Intrinsics


@dataclass
class Frame:
    """One RGB-D frame with its camera pose.

    Shapes and dtypes are checked on construction, so a ``Frame`` that exists is well formed.
    """

    rgb: np.ndarray
    """Color image, uint8 (H, W, 3), RGB channel order."""
    depth: np.ndarray
    """Depth along the optical axis, float32 meters (H, W); 0 = no measurement."""
    pose: np.ndarray
    """Camera-to-world transform, float64 (4, 4), OpenCV camera (x right, y down, z forward)."""
    intrinsics: Intrinsics
    """Pinhole intrinsics of ``rgb`` and ``depth`` (both W x H)."""
    index: int
    """Frame number in the source sequence (not necessarily the position in the dataset)."""
    timestamp: float
    """Capture time in seconds."""
    instances: np.ndarray | None = None
    """Optional ground-truth instance id per pixel, int32 (H, W); 0 = none."""

    def __post_init__(self) -> None:
        """Validate shapes and dtypes (ValueError naming the field)."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if not isinstance(self.rgb, np.ndarray) or self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise ValueError(f"Frame.rgb: expected uint8 ({h}, {w}, 3), got {_describe(self.rgb)}")
        if not isinstance(self.depth, np.ndarray) or self.depth.dtype != np.float32 or self.depth.shape != (h, w):
            raise ValueError(f"Frame.depth: expected float32 ({h}, {w}), got {_describe(self.depth)}")
        pose = np.asarray(self.pose)
        if pose.shape != (4, 4):
            raise ValueError(f"Frame.pose: expected (4, 4), got {_describe(pose)}")
        self.pose = pose.astype(np.float64, copy=False)
        if self.instances is not None:
            inst = np.asarray(self.instances)
            if inst.shape != (h, w) or not np.issubdtype(inst.dtype, np.integer):
                raise ValueError(f"Frame.instances: expected an integer ({h}, {w}) array, got {_describe(inst)}")
            self.instances = inst.astype(np.int32, copy=False)

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.intrinsics.height

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.intrinsics.width


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__
