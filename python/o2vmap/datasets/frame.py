"""The one frame type the pipeline consumes, whatever the source, and the check that admits one."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.geometry import Intrinsics, check_pose

MAX_FRAME_INDEX = 2**32 - 1
"""Largest frame number (the core stores frame numbers as 32-bit unsigned integers)."""


@dataclass
class Frame:
    """One RGB-D frame with its camera pose.

    Every field is checked on construction with :func:`check_frame`, so a ``Frame`` that was just built is well
    formed; consumers that take frames from users (:meth:`o2vmap.mapper.Mapper.add_frame`) check them again, since
    a frame's fields can be replaced after construction.
    """

    rgb: np.ndarray
    """Color image, uint8 (H, W, 3), RGB channel order."""
    depth: np.ndarray
    """Depth along the optical axis, float32 meters (H, W). 0, negative, NaN and infinite values mean no
    measurement: every consumer skips those pixels."""
    pose: np.ndarray
    """Camera-to-world transform, float64 (4, 4), OpenCV camera (x right, y down, z forward); rigid within
    :data:`o2vmap.geometry.RIGID_TOLERANCE` (see :func:`o2vmap.geometry.check_pose`)."""
    intrinsics: Intrinsics
    """Pinhole intrinsics of ``rgb`` and ``depth`` (both W x H)."""
    index: int
    """Frame number in the source sequence (not necessarily the position in the dataset), 0 to
    :data:`MAX_FRAME_INDEX`."""
    timestamp: float
    """Capture time in seconds (finite)."""
    instances: np.ndarray | None = None
    """Optional ground-truth instance id per pixel, int32 (H, W); 0 = none."""

    def __post_init__(self) -> None:
        """Validate every field (ValueError or TypeError naming the field and the frame index)."""
        for name, value in _checked_fields(self).items():
            setattr(self, name, value)

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.intrinsics.height

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.intrinsics.width


def check_frame(frame: object) -> Frame:
    """Check a frame whole, as a consumer must before anything changes (the same rule as on construction).

    Checked: ``index`` an integer in ``[0, MAX_FRAME_INDEX]``; ``timestamp`` a finite number; ``intrinsics`` an
    :class:`~o2vmap.geometry.Intrinsics` passing :func:`~o2vmap.geometry.check_intrinsics`; ``rgb`` uint8
    ``(H, W, 3)`` and ``depth`` float32 ``(H, W)`` of the intrinsics' size; ``pose`` passing
    :func:`~o2vmap.geometry.check_pose`; ``instances`` None or an integer ``(H, W)`` array. Depth values are not
    refused: 0, negative, NaN and infinite values mean no measurement (see :attr:`Frame.depth`).

    Args:
        frame: The frame.

    Returns:
        ``frame`` itself when its fields are already in their canonical dtypes, else a shallow copy with the pose
        as float64 and the instances as int32 (the caller's frame is never modified).

    Raises:
        TypeError: ``frame`` is not a :class:`Frame`, or a field of the wrong type (named).
        ValueError: A field of the wrong shape, dtype or value (the message names ``Frame.<field>`` and the frame
            index).

    Example:
        >>> k = Intrinsics(4, 3, 4.0, 4.0, 1.5, 1.0)
        >>> f = Frame(np.zeros((3, 4, 3), np.uint8), np.ones((3, 4), np.float32), np.eye(4), k, 7, 0.0)
        >>> f.pose = np.diag([2.0, 2.0, 2.0, 1.0])  # replaced after construction
        >>> check_frame(f)
        Traceback (most recent call last):
        ...
        ValueError: Frame.pose (frame 7): not a rigid transform: the rotation part is not orthonormal (max |R^T R - I| = 3, tolerance 0.005; a scaled or sheared matrix)
    """
    if not isinstance(frame, Frame):
        raise TypeError(f"frame: expected an o2vmap.datasets.Frame, got {type(frame).__name__}")
    values = _checked_fields(frame)
    if all(value is getattr(frame, name) for name, value in values.items()):
        return frame
    checked = copy.copy(frame)
    for name, value in values.items():
        setattr(checked, name, value)
    return checked


def _checked_fields(frame: Frame) -> dict[str, Any]:
    """Every field of ``frame`` checked; the canonical value of each (the same object where it already is one)."""
    index = frame.index
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index <= MAX_FRAME_INDEX:
        raise ValueError(f"Frame.index: expected an integer in [0, {MAX_FRAME_INDEX}], got {index!r}")
    index = int(index)
    where = f"(frame {index})"
    stamp = frame.timestamp
    if isinstance(stamp, bool) or not isinstance(stamp, (int, float, np.integer, np.floating)):
        raise TypeError(f"Frame.timestamp {where}: expected a number of seconds, got {type(stamp).__name__}")
    if not math.isfinite(float(stamp)):
        raise ValueError(f"Frame.timestamp {where}: expected a finite number of seconds, got {stamp!r}")
    intrinsics = frame.intrinsics
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(
            f"Frame.intrinsics {where}: expected an o2vmap.geometry.Intrinsics, got {type(intrinsics).__name__}"
        )
    intrinsics.check(f"Frame.intrinsics {where}")
    h, w = intrinsics.height, intrinsics.width
    _check_image(frame.rgb, f"Frame.rgb {where}", np.dtype(np.uint8), (h, w, 3))
    _check_image(frame.depth, f"Frame.depth {where}", np.dtype(np.float32), (h, w), "meters")
    pose = frame.pose
    checked_pose = check_pose(pose, f"Frame.pose {where}")
    if not (isinstance(pose, np.ndarray) and pose.dtype == np.float64 and pose.shape == (4, 4)):
        pose = checked_pose
    values: dict[str, Any] = {"index": frame.index if type(frame.index) is int else index, "pose": pose}
    instances = frame.instances
    if instances is not None:
        integer = isinstance(instances, np.ndarray) and np.issubdtype(instances.dtype, np.integer)
        if not integer or instances.shape != (h, w):
            raise ValueError(
                f"Frame.instances {where}: expected an integer ({h}, {w}) array, got {_describe(instances)}"
            )
        if instances.dtype != np.int32 and instances.size:
            info = np.iinfo(np.int32)
            low, high = int(instances.min()), int(instances.max())
            if low < info.min or high > info.max:
                raise ValueError(f"Frame.instances {where}: ids must fit int32, got values in [{low}, {high}]")
        values["instances"] = instances.astype(np.int32, copy=False)
    return values


def _check_image(value: object, name: str, dtype: np.dtype, shape: tuple[int, ...], unit: str = "") -> None:
    """ValueError naming ``name`` unless ``value`` is a ``dtype`` array of ``shape`` (TypeError for a non-array)."""
    expected = f"{dtype} {shape}" + (f" {unit}" if unit else "")
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, {expected}, got {type(value).__name__}")
    if value.dtype != dtype or value.shape != shape:
        raise ValueError(f"{name}: expected {expected}, got {_describe(value)}")


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__
