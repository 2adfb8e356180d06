"""Depth for the pixels a depth sensor left empty: inpainted inverse depth.

Structured-light and time-of-flight sensors return no depth on black, glossy or grazing surfaces (the 7-Scenes
kitchen's counter top: about 11% of each frame), in the IR shadow beside depth edges and at the image border.
Two parts of o2vmap need a depth there anyway, never as a measurement:

- color-to-depth registration with a camera baseline (:func:`o2vmap.datasets.registration.register_color`)
  needs a depth for every pixel to know where the color camera saw it;
- the field trainer (:class:`o2vmap.field.FieldTrainer`) draws rays at those pixels for the color term of
  the loss and places their samples and voxels around the filled depth (the depth term stays on measured
  pixels).

:func:`fill_depth_holes` inpaints the inverse depth ``1 / z`` (OpenCV's Navier-Stokes inpainting) on a coarse
grid and interpolates it back: inverse depth is affine in the pixel coordinates on a plane, so a hole bounded by
one plane is filled close to that plane, and a hole between two surfaces gets a smooth blend of their
inverse depths. Measured pixels keep their depth exactly.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt


def valid_depth(depth: npt.NDArray[np.floating]) -> npt.NDArray[np.bool_]:
    """Pixels with a measurement: finite and > 0."""
    return np.isfinite(depth) & (depth > 0)


def fill_depth_holes(depth: npt.ArrayLike, *, stride: int = 4, radius: float = 5.0) -> npt.NDArray[np.float32]:
    """Depth with every hole (0, negative or non-finite pixel) filled from the measured depth around it.

    Args:
        depth: ``(H, W)`` depth in meters; 0, negative, NaN or inf = no measurement.
        stride: The inpainting runs on every ``stride``-th pixel in u and v (1 = full resolution) and is
            interpolated bilinearly to the other holes; 4 costs ~8 ms for a 640x480 frame (full resolution
            ~90 ms).
        radius: Inpainting neighbourhood radius, in grid cells.

    Returns:
        float32 ``(H, W)``: the measured depth where there is one, the filled depth (> 0) in the holes. NaN
        everywhere when the frame has no measured pixel.

    Raises:
        ValueError: ``depth`` is not a non-empty 2-D array, or ``stride`` < 1.

    Example:
        >>> d = np.full((8, 8), 2.0, np.float32); d[3:5, 3:5] = 0
        >>> bool(np.allclose(fill_depth_holes(d, stride=1), 2.0))
        True
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth: expected a non-empty (H, W) array, got shape {d.shape}")
    if int(stride) < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride}")
    s = int(stride)
    ok = valid_depth(d)
    if ok.all():
        return d.copy()
    if not ok.any():
        return np.full(d.shape, np.nan, np.float32)
    coarse = d[::s, ::s]
    coarse_ok = ok[::s, ::s]
    if not coarse_ok.any():  # measured pixels only between the grid points: fill at full resolution
        s, coarse, coarse_ok = 1, d, ok
    inv = np.where(coarse_ok, 1.0 / np.where(coarse_ok, coarse, 1.0), 0.0).astype(np.float32)
    filled = cv2.inpaint(inv, (~coarse_ok).astype(np.uint8), float(radius), cv2.INPAINT_NS)
    if s > 1:
        h, w = d.shape
        mx = np.broadcast_to((np.arange(w, dtype=np.float32) / s)[None, :], (h, w))
        my = np.broadcast_to((np.arange(h, dtype=np.float32) / s)[:, None], (h, w))
        filled = cv2.remap(filled, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # inpainting interpolates between measured inverse depths (all > 0); guard rounding at the far end
    lo = float(inv[coarse_ok].min())
    filled = np.maximum(filled, lo)
    return np.where(ok, d, 1.0 / filled).astype(np.float32)
