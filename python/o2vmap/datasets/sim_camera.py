"""The simulated camera: square-pixel intrinsics, the OpenGL projection TinyRenderer uses, metric depth from its z-buffer.

Shared by the simulator (:mod:`o2vmap.datasets.sim`) and its surface ground truth (:mod:`o2vmap.datasets.sim_gt3d`).
"""

from __future__ import annotations

import math

import numpy as np

from o2vmap.geometry import Intrinsics

NEAR = 0.05
"""Near clipping plane, meters."""
FAR = 30.0
"""Far clipping plane, meters (rooms are closed, so nothing is farther)."""
HORIZONTAL_FOV_DEG = 70.0
"""Horizontal field of view of the simulated camera."""


def camera_intrinsics(width: int, height: int, fov_deg: float = HORIZONTAL_FOV_DEG) -> Intrinsics:
    """Square-pixel intrinsics with the principal point at the image centre.

    Args:
        width: Image width in pixels.
        height: Image height in pixels.
        fov_deg: Horizontal field of view, degrees.

    Returns:
        The intrinsics (``cx = (width - 1) / 2``, ``cy = (height - 1) / 2``).
    """
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def projection_matrix(k: Intrinsics, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """The OpenGL projection (row-major) under which TinyRenderer's pixel ``(u, v)`` sees ``K^-1 (u, v, 1)``.

    Args:
        k: Intrinsics.
        near: Near plane, meters.
        far: Far plane, meters.

    Returns:
        float64 (4, 4).
    """
    w, h = k.width, k.height
    return np.array(
        [
            [2.0 * k.fx / w, 0.0, 1.0 - 2.0 * k.cx / w, 0.0],
            [0.0, 2.0 * k.fy / h, 2.0 * (k.cy + 1.0) / h - 1.0, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def linearize_depth(zbuffer: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """Metric depth along the optical axis from an OpenGL z-buffer in ``[0, 1]``.

    Args:
        zbuffer: Window-space depth, any shape.
        near: Near plane used for rendering.
        far: Far plane used for rendering.

    Returns:
        float64 depth in meters, ``near`` at 0 and ``far`` at 1 (``z = f n / (f - (f - n) d)``).
    """
    d = np.asarray(zbuffer, dtype=np.float64)
    return far * near / (far - (far - near) * d)
