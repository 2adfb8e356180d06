"""Pinhole camera intrinsics: the :class:`Intrinsics` type, the one validation rule, and views of a camera.

The rule (:func:`check_intrinsics`), applied wherever intrinsics enter o2vmap (dataset readers, frames, the
mapper, renders, the agent tools): a pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` of finite numbers
with, for an image of ``W x H`` pixels,

- focal lengths ``fx, fy`` in ``[FOCAL_RANGE[0] * min(W, H), FOCAL_RANGE[1] * max(W, H)]`` (0.05 and 50: a
  horizontal field of view between about 1.1 and 169 degrees on a square image; the bounds use the smaller and
  the larger side so that every view made by :meth:`Intrinsics.resized` or :func:`view_intrinsics` of a sane
  camera, even of an extreme aspect ratio, stays inside);
- principal point at most one larger side ``S = max(W, H)`` outside the image: ``cx`` in ``[-S, W + S]`` and
  ``cy`` in ``[-S, H + S]`` (:data:`PRINCIPAL_POINT_MARGIN`; for a 640 x 480 image, ``cx`` in ``[-640, 1280]``
  and ``cy`` in ``[-640, 1120]``; the larger side, not each axis' own, so that a thin centered crop of a
  camera whose principal point is a little off center stays inside).

Anything else (``fx = fy = 1e-30`` puts back-projected points at 1e31 m) is refused with a ValueError naming the
argument and the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FOCAL_RANGE = (0.05, 50.0)
"""Focal lengths must lie in ``[FOCAL_RANGE[0] * min(W, H), FOCAL_RANGE[1] * max(W, H)]`` pixels."""
PRINCIPAL_POINT_MARGIN = 1.0
"""``cx`` must lie in ``[-m S, W + m S]`` and ``cy`` in ``[-m S, H + m S]``, ``S = max(W, H)``, ``m`` this margin."""


def check_intrinsics(
    K: object, width: int | None = None, height: int | None = None, name: str = "K"
) -> npt.NDArray[np.float64]:
    """Validate a 3x3 pinhole camera matrix against the image it describes (the rule of the module docstring).

    Args:
        K: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (array-like).
        width: Image width in pixels. With ``height``, the focal lengths and principal point are checked against
            the image size; without (rays of single pixels, no image known) only finiteness, the pinhole form and
            positive focal lengths are.
        height: Image height in pixels.
        name: Argument name for error messages.

    Returns:
        ``K`` as a new ``(3, 3) float64`` array.

    Raises:
        ValueError: Not a finite pinhole matrix, a focal length or principal point outside the stated range, or a
            size that is not a positive integer (the message names ``name`` and the value).

    Example:
        >>> check_intrinsics([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]], 640, 480).shape
        (3, 3)
        >>> check_intrinsics([[1e-30, 0, 319.5], [0, 1e-30, 239.5], [0, 0, 1]], 640, 480)
        Traceback (most recent call last):
        ...
        ValueError: K: fx = 1e-30 px is outside [24, 3.2e+04] px (0.05 x min(W, H) to 50 x max(W, H), W x H = 640 x 480)
    """
    try:
        matrix = np.array(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 3x3 matrix of numbers ({exc})") from exc
    if matrix.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise ValueError(f"{name}: expected finite values, got {matrix.tolist()}")
    if matrix[0, 1] != 0.0 or matrix[1, 0] != 0.0 or matrix[2].tolist() != [0.0, 0.0, 1.0]:
        raise ValueError(
            f"{name}: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {matrix.tolist()}"
        )
    fx, fy, cx, cy = matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{name}: fx and fy must be positive, got fx = {fx:g}, fy = {fy:g}")
    if width is None and height is None:
        return matrix
    w, h = _image_side(width, f"{name}: width"), _image_side(height, f"{name}: height")
    low, high = FOCAL_RANGE[0] * min(w, h), FOCAL_RANGE[1] * max(w, h)
    for label, value in (("fx", fx), ("fy", fy)):
        if not low <= value <= high:
            raise ValueError(
                f"{name}: {label} = {value:g} px is outside [{low:.3g}, {high:.3g}] px ({FOCAL_RANGE[0]:g} x min(W, H) "
                f"to {FOCAL_RANGE[1]:g} x max(W, H), W x H = {w} x {h})"
            )
    margin = PRINCIPAL_POINT_MARGIN * max(w, h)
    for label, value, side in (("cx", cx, w), ("cy", cy, h)):
        if not -margin <= value <= side + margin:
            raise ValueError(
                f"{name}: {label} = {value:g} px is outside [{-margin:g}, {side + margin:g}] px (at most "
                f"{PRINCIPAL_POINT_MARGIN:g} x max(W, H) outside the image, W x H = {w} x {h})"
            )
    return matrix


def _image_side(value: object, name: str) -> int:
    """An image side as a positive int (integral floats accepted); ValueError naming ``name`` otherwise."""
    try:
        side = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a positive integer number of pixels, got {value!r}") from exc
    if isinstance(value, bool) or not math.isfinite(side) or side != int(side) or side < 1:
        raise ValueError(f"{name}: expected a positive integer number of pixels, got {value!r}")
    return int(side)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (OpenCV convention).

    The pixel with integer indices ``(u, v)`` (column, row) is centred on the camera-frame direction
    ``((u - cx) / fx, (v - cy) / fy, 1)``; a centred principal point is ``cx = (width - 1) / 2``. The values are
    checked on construction with :func:`check_intrinsics` (ValueError naming the field).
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
        """Check that the values describe a real camera (see :func:`check_intrinsics`)."""
        try:
            width, height = _image_side(self.width, "width"), _image_side(self.height, "height")
        except ValueError as exc:
            raise ValueError(
                f"Intrinsics: width and height must be positive integers, got {self.width!r} x {self.height!r}"
            ) from exc
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"Intrinsics.{name}: expected a number, got {value!r}") from exc
            object.__setattr__(self, name, number)
        check_intrinsics(self.matrix(), self.width, self.height, name="Intrinsics")

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix ``K``.

        Returns:
            float64 array ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        """
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    def check(self, name: str = "intrinsics") -> np.ndarray:
        """Re-check these intrinsics with :func:`check_intrinsics` (an instance may have been altered in place).

        Args:
            name: Argument name for error messages.

        Returns:
            The camera matrix ``K``.
        """
        if not isinstance(self.width, int) or not isinstance(self.height, int):
            raise ValueError(f"{name}: width and height must be integers, got {self.width!r} x {self.height!r}")
        return check_intrinsics(self.matrix(), self.width, self.height, name=name)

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


def view_intrinsics(camera: Intrinsics, width: int, height: int) -> Intrinsics:
    """The camera of a ``width`` x ``height`` view of a recorded camera: one focal scale, centered crop.

    Both focal lengths are scaled by the same ``s = max(width / W, height / H)`` (``W x H``: the recorded camera),
    so the ``fx / fy`` ratio is kept and round things stay round whatever the requested aspect ratio; the view is the
    centered crop of the scaled camera image, so it never sees wider than the recorded camera on either axis. The
    principal point is scaled with the pixel-centre convention and shifted by the crop, so a centered one stays
    centered (``cx = (width - 1) / 2``).

    Args:
        camera: The recorded camera.
        width: View width in pixels.
        height: View height in pixels.

    Returns:
        The view's intrinsics.

    Raises:
        ValueError: A side < 1 (named).

    Example:
        >>> view = view_intrinsics(Intrinsics(320, 240, 277.0, 277.0, 159.5, 119.5), 320, 320)
        >>> [round(v, 2) for v in (view.fx, view.fy, view.cx, view.cy)]  # 320x240 -> 320x320: s = 4/3
        [369.33, 369.33, 159.5, 159.5]
    """
    width, height = _image_side(width, "width"), _image_side(height, "height")
    scale = max(width / camera.width, height / camera.height)
    # scaled pixel-centre principal point, minus the offset of the centered crop
    cx = (camera.cx + 0.5) * scale - 0.5 - 0.5 * (camera.width * scale - width)
    cy = (camera.cy + 0.5) * scale - 0.5 - 0.5 * (camera.height * scale - height)
    return Intrinsics(width, height, camera.fx * scale, camera.fy * scale, cx, cy)
