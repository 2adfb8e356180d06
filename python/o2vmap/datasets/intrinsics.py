"""Pinhole camera intrinsics shared by every dataset reader and writer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (OpenCV convention).

    The pixel with integer indices ``(u, v)`` (column, row) is centred on the camera-frame direction
    ``((u - cx) / fx, (v - cy) / fy, 1)``; a centred principal point is ``cx = (width - 1) / 2``.
    """

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, in pixels."""
    fy: float
    """Focal length along y, in pixels."""
    cx: float
    """Principal point x (column), in pixels."""
    cy: float
    """Principal point y (row), in pixels."""

    def __post_init__(self) -> None:
        """Check that the values describe a real camera."""
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Intrinsics: width and height must be positive, got {self.width}x{self.height}")
        values = np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"Intrinsics: fx, fy, cx, cy must be finite, got {values.tolist()}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics: fx and fy must be positive, got fx={self.fx}, fy={self.fy}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix ``K``.

        Returns:
            float64 array ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        """
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, width: int, height: int) -> Intrinsics:
        """Build intrinsics from a 3x3 (or the top-left of a 4x4) camera matrix.

        Args:
            matrix: Camera matrix; only ``K[0,0], K[1,1], K[0,2], K[1,2]`` are used.
            width: Image width in pixels.
            height: Image height in pixels.

        Returns:
            The intrinsics.
        """
        k = np.asarray(matrix, dtype=np.float64)
        if k.ndim != 2 or k.shape[0] < 3 or k.shape[1] < 3:
            raise ValueError(f"Intrinsics.from_matrix: expected a 3x3 or 4x4 matrix, got shape {k.shape}")
        return cls(width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2])

    def resized(self, width: int, height: int) -> Intrinsics:
        """The intrinsics of the same camera for an image resized to ``width`` x ``height``.

        Args:
            width: New width in pixels.
            height: New height in pixels.

        Returns:
            Scaled intrinsics (the pixel-centre convention is kept: ``c' = (c + 0.5) * s - 0.5``).
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5
        )

    def to_dict(self) -> dict[str, float | int]:
        """The intrinsics as a plain dict (``width, height, fx, fy, cx, cy``)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
