"""Color-to-depth registration for sensors whose color and depth cameras have different intrinsics.

Some datasets (raw 7-Scenes among them) store the color image of the RGB camera and the depth image of the IR
camera without registering one to the other: the same pixel index looks along different rays. Mapping then
pairs each depth sample with the color of a neighbouring point, which blurs every fused color and costs several
dB of PSNR. Measured on the 7-Scenes kitchen (``tests/test_datasets_registration.py``,
``test_real_sevenscenes_is_registered``): frame 0's color warped into frame 20 through frame 20's depth matches
frame 20's color at 23.1 dB as stored and at 27.8 dB after this registration with the 525 px color focal length;
in ``o2vmap bench field`` the held-out color PSNR of the neural field rose from 18.3 to 19.2 dB.

:func:`register_color` resamples the color image onto the depth camera's pixel grid. Without a baseline, depth
pixel ``(u, v)`` takes the color at ``K_color K_depth^-1 (u, v, 1)`` (the two cameras share their optical
centre). A Kinect's color camera sits a few centimetres beside its IR camera, which leaves a parallax of
``f t / z`` pixels (about 9 px at 1.5 m for 2.5 cm): with the frame's depth and the translation ``t`` of the
color camera (a point ``X`` of the depth camera is ``X + t`` in the color camera), pixel ``(u, v)`` at depth
``z`` takes the color at ``K_color (z K_depth^-1 (u, v, 1) + t)``; pixels without depth use the inpainted
depth of :func:`o2vmap.geometry.fill_depth_holes`. Occlusions between the two viewpoints are not
modelled (a band of a few pixels beside depth edges takes the color of the nearer surface). On the 7-Scenes
kitchen the baseline raises the agreement of warped colors (frame pairs 0-20, 40-46, 80-86) from 29.62 to
30.22 dB; in ``o2vmap bench field`` (seed 0, 12 stratified samples, no hole rays) it raises the held-out PSNR on pixels
with measured depth from 20.37 to 21.43 dB and lowers it on the whole image from 20.00 to 19.72 dB: without a
baseline, colors of the depth-less counter top had leaked onto the surfaces the counter's rays reach, which
happened to fit the counter's own old targets. The field's hole rays (``sampling.hole_rays``) learn those
pixels instead (20.52 dB on the whole image with 12 stratified samples per ray, 20.23 dB with the
preset's 8).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from o2vmap.geometry import Intrinsics, fill_depth_holes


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


@lru_cache(maxsize=8)
def _rays(depth_k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` of ``K_depth^-1 (u, v, 1)`` for every depth pixel (float64, read-only)."""
    u = np.arange(depth_k.width, dtype=np.float64)
    v = np.arange(depth_k.height, dtype=np.float64)
    x = np.broadcast_to(((u - depth_k.cx) / depth_k.fx)[None, :], (depth_k.height, depth_k.width))
    y = np.broadcast_to(((v - depth_k.cy) / depth_k.fy)[:, None], (depth_k.height, depth_k.width))
    return x, y


def check_translation(translation: object) -> tuple[float, float, float]:
    """The color camera's translation as 3 floats (meters).

    Raises:
        ValueError: Not 3 finite numbers (names ``translation``).
    """
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"translation: expected 3 finite numbers (meters), got {translation!r}")
    return float(t[0]), float(t[1]), float(t[2])


def _baseline_maps(
    depth: np.ndarray, depth_k: Intrinsics, color_k: Intrinsics, t: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ``cv2.remap`` maps: each depth pixel's point, moved into the color camera and projected."""
    z = fill_depth_holes(depth).astype(np.float64)
    x, y = _rays(depth_k)
    inf_x, inf_y = _maps(depth_k, color_k)
    zc = z + t[2]
    # no depth anywhere (NaN) or a point behind the color camera: the ray's direction (the map without baseline)
    ok = np.isfinite(zc) & (zc > 1e-3)
    zs = np.where(ok, zc, 1.0)
    map_x = np.where(ok, color_k.fx * (x * z + t[0]) / zs + color_k.cx, inf_x).astype(np.float32)
    map_y = np.where(ok, color_k.fy * (y * z + t[1]) / zs + color_k.cy, inf_y).astype(np.float32)
    return map_x, map_y


def register_color(
    rgb: np.ndarray,
    depth_intrinsics: Intrinsics,
    color_intrinsics: Intrinsics,
    depth: np.ndarray | None = None,
    translation: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """Resample a color image onto the depth camera's pixel grid (bilinear; borders replicated).

    Args:
        rgb: uint8 ``(H_c, W_c, 3)`` color image of the color camera (``color_intrinsics`` describes it).
        depth_intrinsics: Intrinsics of the depth image (the geometry the result takes).
        color_intrinsics: Intrinsics of the color camera.
        depth: ``(H, W)`` depth image in meters (0 / NaN = none), needed with a ``translation``.
        translation: ``(tx, ty, tz)`` meters: a point ``X`` of the depth camera is ``X + t`` in the color
            camera. None or zeros: the cameras share their optical centre (``depth`` is not used).

    Returns:
        uint8 ``(depth_intrinsics.height, depth_intrinsics.width, 3)`` colors, pixel ``(u, v)`` seen along the
        depth camera's ray of ``(u, v)``.

    Raises:
        ValueError: ``rgb`` is not ``(H, W, 3)`` or its size differs from ``color_intrinsics``; a non-zero
            ``translation`` without a ``depth`` of the depth camera's size; ``translation`` not 3 finite numbers.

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
    t = (0.0, 0.0, 0.0) if translation is None else check_translation(translation)
    if t == (0.0, 0.0, 0.0):
        if depth_intrinsics == color_intrinsics:
            return rgb
        mx, my = _maps(depth_intrinsics, color_intrinsics)
    else:
        shape = (depth_intrinsics.height, depth_intrinsics.width)
        if depth is None or np.shape(depth) != shape:
            got = "none" if depth is None else f"shape {np.shape(depth)}"
            raise ValueError(f"depth: a translation needs the depth image of shape {shape}, got {got}")
        mx, my = _baseline_maps(np.asarray(depth), depth_intrinsics, color_intrinsics, t)
    return cv2.remap(np.ascontiguousarray(rgb), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
