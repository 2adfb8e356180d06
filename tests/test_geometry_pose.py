"""The pose rule (check_pose / pose_problem) against a plain SVD reference, and look-at poses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2vmap.geometry import NON_FINITE, RIGID_TOLERANCE, check_pose, check_vector3, look_at, pose_problem


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion (w, x, y, z)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _pose(rotation: np.ndarray, translation: tuple[float, float, float] = (0.5, -1.0, 2.0)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def _reference_is_rigid(pose: np.ndarray) -> bool:
    """Plain reference of the rule: singular values and determinant of R, bottom row, finiteness."""
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        return False
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-6:
        return False
    r = pose[:3, :3]
    # R^T R = V S^2 V^T, so max |R^T R - I| is bounded by max |s^2 - 1| and reaches it on a diagonal entry
    # only for axis-aligned stretches: compare on the matrix itself, computed independently of the module
    gram = np.einsum("ji,jk->ik", r, r)
    return bool(np.abs(gram - np.eye(3)).max() <= RIGID_TOLERANCE and abs(np.linalg.det(r) - 1) <= RIGID_TOLERANCE)


ROTATION = _rotation(np.array([0.9, 0.2, -0.3, 0.25]))
SHEAR = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("pose", "fragment"),
    [
        (np.eye(3), "shape (3, 3)"),
        (np.eye(4)[:3], "shape (3, 4)"),
        ("not a pose", "4x4 matrix of numbers"),
        ([[1, 2], [3]], "4x4 matrix of numbers"),
        (np.where(np.eye(4) > 0, np.nan, 0.0), "finite"),
        (_pose(ROTATION, (np.inf, 0.0, 0.0)), "finite"),
        (np.vstack([_pose(ROTATION)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row"),
        (_pose(3.0 * ROTATION), "orthonormal"),  # scale x3
        (_pose(SHEAR @ ROTATION), "orthonormal"),  # shear
        (_pose(ROTATION @ np.diag([1.0, 1.0, -1.0])), "determinant -1 (a reflection)"),  # det -1
        (_pose((1 + 4 * RIGID_TOLERANCE) * ROTATION), "orthonormal"),  # just outside the tolerance
    ],
)
def test_check_pose_refuses_with_the_name_and_the_reason(pose: object, fragment: str) -> None:
    with pytest.raises(ValueError, match="^my_pose: ") as error:
        check_pose(pose, "my_pose")
    assert fragment in str(error.value)
    assert pose_problem(pose) is not None


def test_check_pose_accepts_rigid_poses_and_returns_a_float64_copy() -> None:
    pose = _pose(ROTATION).astype(np.float32)  # float32 rounding stays far inside the tolerance
    checked = check_pose(pose)
    assert checked.dtype == np.float64 and checked.shape == (4, 4) and checked is not pose
    np.testing.assert_array_equal(checked, pose.astype(np.float64))
    recorded = _pose((1 + 2e-4) * ROTATION)  # the 7-Scenes kitchen's worst frame strays 1.9e-4 in scale
    assert pose_problem(recorded) is None
    checked[0, 0] = 5.0
    assert pose[0, 0] != 5.0  # a copy: the caller's array is not aliased


def test_flat_poses_only_where_asked() -> None:
    pose = _pose(ROTATION)
    np.testing.assert_array_equal(check_pose(pose.reshape(-1).tolist(), flat=True), pose)
    with pytest.raises(ValueError, match="shape"):
        check_pose(pose.reshape(-1))
    with pytest.raises(ValueError, match="4x4 matrix or 16 numbers"):
        check_pose(np.zeros(15), flat=True)


def test_pose_problem_tells_lost_tracking_apart() -> None:
    lost = np.full((4, 4), -np.inf)
    assert pose_problem(lost) == NON_FINITE
    assert pose_problem(_pose(3.0 * ROTATION)) != NON_FINITE
    assert pose_problem(np.eye(4)) is None


@settings(max_examples=60, deadline=None)
@given(
    q=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1),
    translation=st.tuples(*[st.floats(-100, 100, allow_nan=False)] * 3),
    stretch=st.tuples(*[st.floats(0.97, 1.03, allow_nan=False)] * 3),
    flip=st.booleans(),
)
def test_check_pose_agrees_with_the_reference(
    q: tuple[float, ...], translation: tuple[float, float, float], stretch: tuple[float, ...], flip: bool
) -> None:
    rotation = _rotation(np.array(q)) @ np.diag(stretch)
    if flip:
        rotation = -rotation
    pose = _pose(rotation, translation)
    expected = _reference_is_rigid(pose)
    assert (pose_problem(pose) is None) == expected
    if expected:
        check_pose(pose)
    else:
        with pytest.raises(ValueError, match="^pose: not a rigid transform"):
            check_pose(pose)


@pytest.mark.parametrize(
    ("eye", "target", "up"),
    [
        ((2.0, 0.5, 1.5), (0.0, 0.0, 0.7), (0.0, 0.0, 1.0)),
        ((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        ((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # looking straight down: up is parallel
        ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # no up given
    ],
)
def test_look_at_is_rigid_and_aims_at_the_target(eye: tuple, target: tuple, up: tuple) -> None:
    pose = look_at(eye, target, up)
    check_pose(pose)
    forward = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    np.testing.assert_allclose(pose[:3, 2], forward, atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], eye)
    if abs(float(np.dot(forward, up))) < 0.99 and np.linalg.norm(up) > 0:
        assert float(np.dot(-pose[:3, 1], up)) > 0  # image up (-y) leans towards the world's up


def test_look_at_matches_the_plain_construction() -> None:
    # the textbook construction (x = z cross up, y = z cross x), as the simulator's trajectories used
    eye, target, up = np.array([-2.0, 1.9, 0.7]), np.array([-2.3, 0.3, 0.0]), np.array([0.0, 0.0, 1.0])
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    np.testing.assert_array_equal(look_at(eye, target, up)[:3, :3], np.stack([x, y, z], axis=1))


def test_look_at_and_vectors_name_bad_input() -> None:
    with pytest.raises(ValueError, match="eye"):
        look_at((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="target"):
        look_at((1.0, 2.0, 3.0), (1.0, 2.0))
    with pytest.raises(ValueError, match="up"):
        look_at((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (np.nan, 0.0, 1.0))
    with pytest.raises(ValueError, match="centroid"):
        check_vector3("abc", "centroid")
