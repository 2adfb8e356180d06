"""Camera poses: the one validation rule (:func:`check_pose`, reasons from :func:`pose_problem`) and look-at poses.

Poses are camera-to-world ``(4, 4)`` matrices in the OpenCV camera convention (x right, y down, z forward), as
everywhere in o2vmap. The rule, applied wherever a pose enters (frames, the mapper, renders, the CLI's ``--pose``,
the agent tools): shape ``(4, 4)``, finite, bottom row ``[0, 0, 0, 1]`` (within :data:`BOTTOM_ROW_TOLERANCE`) and
a rigid rotation part ``R``: ``max |R^T R - I| <= RIGID_TOLERANCE`` and ``|det R - 1| <= RIGID_TOLERANCE``.

:data:`RIGID_TOLERANCE` = 5e-3 lets the singular values of ``R`` stray about 0.25% from 1, at most 3 cm of
distortion at the mapper's 12 m far limit (7.5 mm at 3 m, under a twentieth of a 16 cm base voxel). Recorded
trajectories stay well inside it: the worst of the 1000 frames of the 7-Scenes kitchen sequence has
``max |R^T R - I|`` = 3.8e-4 and ``|det R - 1|`` = 5.4e-4 (13x and 9x inside); a scaled (x3), sheared or
mirrored (det -1) matrix is far outside.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

RIGID_TOLERANCE = 5e-3
"""Largest ``max |R^T R - I|`` and ``|det R - 1|`` accepted for the rotation part of a rigid pose."""
BOTTOM_ROW_TOLERANCE = 1e-6
"""Largest deviation of a pose's bottom row from ``[0, 0, 0, 1]``."""


NON_FINITE = "non-finite values"
"""The :func:`pose_problem` reason of a pose with NaN or infinite entries (e.g. lost tracking, ScanNet's ``-inf``)."""


def pose_problem(pose: object) -> str | None:
    """Why ``pose`` breaks the pose rule (module docstring), or None when it is a valid camera-to-world pose.

    Args:
        pose: The 4x4 matrix (array-like).

    Returns:
        None for a valid pose; otherwise a short reason: :data:`NON_FINITE` for NaN or infinite entries (checked
        first, so readers can tell lost tracking from a broken matrix), else what is wrong and by how much.

    Example:
        >>> pose_problem(np.eye(4)) is None
        True
        >>> pose_problem(np.diag([1.0, 1.0, -1.0, 1.0]))
        'not a rigid transform: the rotation part has determinant -1 (a reflection), expected +1 within 0.005'
    """
    try:
        matrix = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        return f"expected a 4x4 matrix of numbers ({exc})"
    if matrix.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {matrix.shape}"
    if not np.isfinite(matrix).all():
        return NON_FINITE
    if np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0]).max() > BOTTOM_ROW_TOLERANCE:
        return f"the last row is {matrix[3].tolist()}, expected [0, 0, 0, 1]"
    rotation = matrix[:3, :3]
    orthonormal_error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if orthonormal_error > RIGID_TOLERANCE:
        return (
            f"not a rigid transform: the rotation part is not orthonormal (max |R^T R - I| = {orthonormal_error:.3g}, "
            f"tolerance {RIGID_TOLERANCE:g}; a scaled or sheared matrix)"
        )
    determinant = float(np.linalg.det(rotation))
    if abs(determinant - 1.0) > RIGID_TOLERANCE:
        mirror = " (a reflection)" if determinant < 0 else ""
        return (
            f"not a rigid transform: the rotation part has determinant {determinant:.6g}{mirror}, expected +1 within "
            f"{RIGID_TOLERANCE:g}"
        )
    return None


def check_pose(pose: object, name: str = "pose", *, flat: bool = False) -> npt.NDArray[np.float64]:
    """Validate a camera-to-world pose (the rule of the module docstring; reasons from :func:`pose_problem`).

    Args:
        pose: The 4x4 matrix (array-like).
        name: Argument name for error messages.
        flat: Also accept 16 numbers in row-major order (the agent tools' JSON form).

    Returns:
        The pose as a new ``(4, 4) float64`` array.

    Raises:
        ValueError: Not a 4x4 matrix of finite numbers, a bottom row other than ``[0, 0, 0, 1]``, or a rotation
            part that is not orthonormal with determinant +1 within :data:`RIGID_TOLERANCE` (the message names
            ``name`` and says which).

    Example:
        >>> check_pose(np.eye(4)).shape
        (4, 4)
        >>> check_pose(np.diag([3.0, 3.0, 3.0, 1.0]), "frame.pose")
        Traceback (most recent call last):
        ...
        ValueError: frame.pose: not a rigid transform: the rotation part is not orthonormal (max |R^T R - I| = 8, tolerance 0.005; a scaled or sheared matrix)
    """
    try:
        matrix = np.array(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a 4x4 matrix of numbers ({exc})") from exc
    if flat and matrix.shape == (16,):
        matrix = matrix.reshape(4, 4)
    if flat and matrix.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix or 16 numbers, got shape {matrix.shape}")
    problem = pose_problem(matrix)
    if problem == NON_FINITE:
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")
    if problem is not None:
        raise ValueError(f"{name}: {problem}")
    return matrix


def check_vector3(values: Sequence[float] | npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    """Three finite numbers as a new float64 ``(3,)`` array.

    Args:
        values: The numbers (any array-like of 3 elements).
        name: Argument name for error messages.

    Returns:
        The vector.

    Raises:
        ValueError: Not three finite numbers (the message names ``name``).

    Example:
        >>> check_vector3([1, 2, 3], "eye").tolist()
        [1.0, 2.0, 3.0]
    """
    try:
        vector = np.array(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected 3 finite numbers ({exc})") from exc
    if vector.shape != (3,) or not np.isfinite(vector).all():
        raise ValueError(f"{name}: expected 3 finite numbers, got {vector.tolist()}")
    return vector


def look_at(
    eye: Sequence[float] | npt.ArrayLike,
    target: Sequence[float] | npt.ArrayLike,
    up: Sequence[float] | npt.ArrayLike = (0.0, 0.0, 1.0),
) -> npt.NDArray[np.float64]:
    """Camera-to-world pose (OpenCV camera) at ``eye`` looking at ``target``, image "up" along ``up``.

    The camera's z axis points from ``eye`` to ``target``, its x axis along ``z x up`` and its y axis (image down)
    along ``z x x``. When ``up`` is (nearly) parallel to the viewing direction (or zero), +z or else +y is used
    instead, so every ``eye != target`` gives a valid pose.

    Args:
        eye: ``(3,)`` camera centre (world, meters).
        target: ``(3,)`` point the optical axis passes through.
        up: ``(3,)`` world direction that should point up in the image (default +z).

    Returns:
        float64 ``(4, 4)`` rigid pose.

    Raises:
        ValueError: ``eye`` equals ``target``, or an input is not three finite numbers (named).

    Example:
        >>> pose = look_at([2.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        >>> pose[:3, 2].round(6).tolist()  # the camera looks along -x
        [-1.0, 0.0, 0.0]
    """
    eye_v = check_vector3(eye, "eye")
    target_v = check_vector3(target, "target")
    up_v = check_vector3(up, "up")
    forward = target_v - eye_v
    length = float(np.linalg.norm(forward))
    if length < 1e-9:
        raise ValueError("eye: equals target (no viewing direction)")
    forward /= length
    right = np.zeros(3)
    for candidate in (up_v, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])):
        scale = float(np.linalg.norm(candidate))
        right = np.cross(forward, candidate / scale) if scale > 1e-12 else right
        if float(np.linalg.norm(right)) > 1e-3:
            break
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye_v
    return pose
