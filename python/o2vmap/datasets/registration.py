"""Color-to-depth registration for sensors whose color and depth cameras have different intrinsics.

Some datasets (raw 7-Scenes among them) store the color image of the RGB camera and the depth image of the IR
camera without registering one to the other: the same pixel index looks along different rays. Mapping then
pairs each depth sample with the color of a neighbouring point, which blurs every fused color and costs several
dB of PSNR. Measured on the 7-Scenes kitchen (``tests/test_datasets_registration.py``,
``test_real_sevenscenes_is_registered``): frame 0's color warped into frame 20 through frame 20's depth matches
frame 20's color at 23.1 dB as stored and at 27.8 dB after this registration with the 525 px color focal length;
in ``o2vmap bench field`` the held-out color PSNR of the neural field rose from 18.3 to 19.2 dB.

:func:`register_color` resamples the color image onto the depth camera's pixel grid: depth pixel ``(u, v)``
takes the color at ``K_color K_depth^-1 (u, v, 1)``. It assumes the two cameras share their optical centre;
the few centimetres of baseline of a Kinect leave a residual parallax of a few pixels that depends on depth and
is not corrected.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from o2vmap.datasets.intrinsics import Intrinsics


@lru_cache(maxsize=8)
def _maps(depth_k: Intrinsics, color_k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` coordinate maps (float32, depth-image sized) from depth pixels to color pixels."""
    u = np.arange(depth_k.width, dtype=np.float64)
    v = np.arange(depth_k.height, dtype=np.float64)
    map_x = (u - depth_k.cx) / depth_k.fx * color_k.fx + color_k.cx
    map_y = (v - depth_k.cy) / depth_k.fy * color_k.fy + color_k.cy
    mx = np.broadcast_to(map_x[None, :], (depth_k.height, depth_k.width)).astype(np.float32)
    my = np.broadcast_to(map_y[:, None], (depth_k.height, depth_k.width)).astype(np.float32)
    mx.setflags(write=False)
    my.setflags(write=False)
    return mx, my


def register_color(rgb: np.ndarray, depth_intrinsics: Intrinsics, color_intrinsics: Intrinsics) -> np.ndarray:
    """Resample a color image onto the depth camera's pixel grid (bilinear; borders replicated).

    Args:
        rgb: uint8 ``(H_c, W_c, 3)`` color image of the color camera (``color_intrinsics`` describes it).
        depth_intrinsics: Intrinsics of the depth image (the geometry the result takes).
        color_intrinsics: Intrinsics of the color camera.

    Returns:
        uint8 ``(depth_intrinsics.height, depth_intrinsics.width, 3)`` colors, pixel ``(u, v)`` seen along the
        depth camera's ray of ``(u, v)``.

    Raises:
        ValueError: ``rgb`` is not ``(H, W, 3)`` or its size differs from ``color_intrinsics``.

    Example:
        >>> k = Intrinsics(4, 3, 2.0, 2.0, 1.5, 1.0)
        >>> img = np.arange(36, dtype=np.uint8).reshape(3, 4, 3)
        >>> bool((register_color(img, k, k) == img).all())
        True
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected an (H, W, 3) image, got shape {rgb.shape}")
    if rgb.shape[:2] != (color_intrinsics.height, color_intrinsics.width):
        raise ValueError(
            f"rgb: image is {rgb.shape[1]}x{rgb.shape[0]} but color_intrinsics are for "
            f"{color_intrinsics.width}x{color_intrinsics.height}"
        )
    if depth_intrinsics == color_intrinsics:
        return rgb
    mx, my = _maps(depth_intrinsics, color_intrinsics)
    return cv2.remap(np.ascontiguousarray(rgb), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
