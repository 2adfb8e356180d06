"""Lens distortion of dataset cameras: undistort to the pinhole camera of the same ``K``, or refuse clearly.

Supported models (OpenCV's, which ROS ``CameraInfo`` and nerfstudio's ``OPENCV`` camera use): ``plumb_bob``
(``k1 k2 p1 p2 k3``) and ``rational_polynomial`` (``k1 k2 p1 p2 k3 k4 k5 k6``). The undistorted image keeps the
camera matrix ``K`` (pixels near the border that no source pixel reaches stay 0 in depth and black in color). Color
is resampled bilinearly; depth by nearest neighbour, so no depth is invented between a foreground and a background
surface. Other models (``equidistant`` fisheye, ...) with non-zero coefficients are refused.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from o2vmap.datasets.errors import DatasetError
from o2vmap.geometry import Intrinsics

SUPPORTED_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
"""Distortion model -> number of coefficients OpenCV reads."""


def check_distortion(model: str, coefficients: tuple[float, ...], where: str) -> tuple[float, ...] | None:
    """The coefficients to undistort with, or None when there is no distortion.

    Args:
        model: Distortion model name (``plumb_bob``, ``rational_polynomial``, ... ; empty = plumb_bob).
        coefficients: Its coefficients.
        where: Names the camera in the error.

    Returns:
        The coefficients padded / cut to what the model uses, or None when all are zero.

    Raises:
        DatasetError: A model other than the supported ones with a non-zero coefficient, or non-finite values.
    """
    coeffs = tuple(float(c) for c in coefficients)
    if not all(np.isfinite(coeffs)):
        raise DatasetError(f"{where}: distortion coefficients must be finite, got {list(coeffs)}")
    if not any(abs(c) > 0 for c in coeffs):
        return None
    name = model.strip().lower() or "plumb_bob"
    if name not in SUPPORTED_MODELS:
        raise DatasetError(
            f"{where}: distortion model {model!r} with coefficients {list(coeffs)} is not supported (only"
            f" {', '.join(SUPPORTED_MODELS)} are undistorted); rectify the images first"
        )
    n = SUPPORTED_MODELS[name]
    if any(abs(c) > 0 for c in coeffs[n:]):
        raise DatasetError(f"{where}: {name} takes {n} coefficients, got non-zero extra ones in {list(coeffs)}")
    return (coeffs + (0.0,) * n)[:n]


@lru_cache(maxsize=8)
def _maps(intrinsics: Intrinsics, coefficients: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    k = intrinsics.matrix()
    size = (intrinsics.width, intrinsics.height)
    mx, my = cv2.initUndistortRectifyMap(k, np.asarray(coefficients), None, k, size, cv2.CV_32FC1)
    mx.setflags(write=False)
    my.setflags(write=False)
    return mx, my


def undistort(image: np.ndarray, intrinsics: Intrinsics, coefficients: tuple[float, ...], depth: bool) -> np.ndarray:
    """The image as the undistorted pinhole camera ``intrinsics`` would see it.

    Args:
        image: ``(H, W, 3)`` uint8 color or ``(H, W)`` float32 depth, of the size of ``intrinsics``.
        intrinsics: The camera matrix, kept by the result.
        coefficients: As returned by :func:`check_distortion`.
        depth: Nearest-neighbour resampling (depth) instead of bilinear (color).

    Returns:
        The undistorted image, same shape and dtype.

    Example:
        >>> k = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
        >>> img = np.full((6, 8), 2.0, np.float32)
        >>> float(undistort(img, k, (0.01, 0.0, 0.0, 0.0, 0.0), depth=True)[3, 4])
        2.0
    """
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"image: expected {intrinsics.width}x{intrinsics.height}, got {image.shape[1]}x{image.shape[0]}"
        )
    mx, my = _maps(intrinsics, tuple(coefficients))
    mode = cv2.INTER_NEAREST if depth else cv2.INTER_LINEAR
    return cv2.remap(np.ascontiguousarray(image), mx, my, mode, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
