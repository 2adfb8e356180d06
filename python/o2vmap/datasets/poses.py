"""Reading and validating camera-to-world poses from text files.

Non-finite poses: the only documented marker of a frame without a pose is ScanNet's lost-tracking matrix, every
entry ``-inf``, in a per-frame pose file (``pose/N.txt``; 7-Scenes' ``frame-N.pose.txt`` files are read by the
same rule). Such frames are skipped, recorded in the dataset's ``skipped`` list and counted in a logged warning;
the frames kept keep their source numbers (``Frame.index``), while positions in the dataset (and so ``--frames``)
count the frames kept. Any other non-finite pose, and any non-finite value in a trajectory of pose lines (o2v
``poses.txt``, Replica ``traj.txt``, TUM ``groundtruth.txt``: formats with no such marker), is refused with a
:class:`~o2vmap.datasets.errors.DatasetError` naming the file and line, rather than skipped (which would shift
every later frame of a selection).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np

from o2vmap.datasets.base import FrameRecord, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.geometry.pose import NON_FINITE, pose_problem

InvalidPoses = Literal["raise", "skip"]
"""Policy for poses that are finite but not rigid."""

logger = logging.getLogger(__name__)


def is_lost(reason: str | None) -> bool:
    """Whether a :func:`~o2vmap.geometry.pose_problem` reason says NaN or inf entries (``NON_FINITE``)."""
    return reason == NON_FINITE


def is_lost_tracking_marker(matrix: np.ndarray) -> bool:
    """Whether ``matrix`` is ScanNet's lost-tracking marker: a 4x4 matrix whose every entry is ``-inf``."""
    m = np.asarray(matrix, dtype=np.float64)
    return m.shape == (4, 4) and bool(np.all(np.isneginf(m)))


def _parse_floats(text: str, where: str) -> np.ndarray:
    try:
        return np.array([float(t) for t in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"{where}: cannot parse numbers ({exc}): {text.strip()[:80]!r}") from None


def read_matrix_file(path: Path) -> np.ndarray:
    """Read a 4x4 pose stored as 4 text lines of 4 numbers (7-Scenes, ScanNet, tsdf-fusion).

    Args:
        path: The text file.

    Returns:
        The (4, 4) float64 matrix, not yet validated (see :func:`~o2vmap.geometry.pose_problem`).

    Raises:
        FileNotFoundError: The file is missing.
        DatasetError: A line does not hold 4 numbers, or there are not 4 such lines (names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose file not found: {path}")
    rows: list[np.ndarray] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        values = _parse_floats(line, f"{path}:{number}")
        if values.size != 4:
            raise DatasetError(f"{path}:{number}: expected 4 numbers per line, got {values.size}")
        rows.append(values)
    if len(rows) != 4:
        raise DatasetError(f"{path}: expected 4 lines of 4 numbers, got {len(rows)} lines")
    return np.stack(rows)


def read_pose_lines(path: Path) -> list[tuple[int, np.ndarray]]:
    """Read a trajectory of one row-major 4x4 pose (16 numbers) per line.

    Used for o2v ``poses.txt`` and Replica ``traj.txt``. Blank and ``#`` lines are ignored.

    Args:
        path: The text file.

    Returns:
        ``(line number, (4, 4) matrix)`` per pose line, not yet validated.

    Raises:
        FileNotFoundError: The file is missing.
        DatasetError: A line does not hold 16 numbers (names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    out: list[tuple[int, np.ndarray]] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        values = _parse_floats(line, f"{path}:{number}")
        if values.size != 16:
            raise DatasetError(f"{path}:{number}: expected 16 numbers (row-major 4x4), got {values.size}")
        out.append((number, values.reshape(4, 4)))
    return out


def quaternion_pose(translation: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """A 4x4 transform from a translation and a unit quaternion ``(qx, qy, qz, qw)`` (TUM order).

    Args:
        translation: (3,) translation.
        quaternion_xyzw: (4,) quaternion; normalised here.

    Returns:
        The (4, 4) float64 transform; all NaN when the quaternion has zero norm.
    """
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    m = np.eye(4)
    if not np.isfinite(norm) or norm < 1e-12:
        m[:3, :] = np.nan
        return m
    x, y, z, w = q / norm
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = translation
    return m


def accept_pose(
    matrix: np.ndarray,
    source: str,
    skipped: list[Skipped],
    invalid_poses: InvalidPoses = "raise",
    lost_tracking_marker: bool = False,
) -> bool:
    """Validate one pose read from ``source``; record or raise when it is invalid.

    A non-finite pose (NaN or inf) raises, except ScanNet's lost-tracking marker (every entry ``-inf``) where
    ``lost_tracking_marker`` is True (the per-frame pose files of :func:`records_from_pose_files`): that one is
    skipped and recorded in ``skipped``. Other invalid poses (not rigid, bad last row) raise unless
    ``invalid_poses == "skip"``.

    Args:
        matrix: The (4, 4) pose.
        source: ``"file:line"`` or the file, used in the message.
        skipped: Where skipped poses are recorded.
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses (finite ones: a NaN or inf always raises).
        lost_tracking_marker: Skip a matrix of ``-inf`` (the format documents it as lost tracking).

    Returns:
        True when the pose is valid and the frame should be kept.

    Raises:
        DatasetError: A non-finite pose that is not the lost-tracking marker, or a non-rigid pose with
            ``invalid_poses == "raise"`` (names the file and line).
    """
    reason = pose_problem(matrix)
    if reason is None:
        return True
    if is_lost(reason):
        if lost_tracking_marker and is_lost_tracking_marker(matrix):
            skipped.append(Skipped(source, "invalid pose: non-finite values (the lost-tracking marker, all -inf)"))
            return False
        marker = "only a matrix of -inf marks lost tracking" if lost_tracking_marker else "no lost-tracking marker"
        raise DatasetError(f"{source}: invalid camera-to-world pose: non-finite values (NaN or inf; {marker})")
    if invalid_poses == "skip":
        skipped.append(Skipped(source, f"invalid pose: {reason}"))
        return False
    raise DatasetError(f"{source}: invalid camera-to-world pose: {reason} (pass invalid_poses='skip' to skip it)")


def records_from_pose_files(
    root: Path,
    located: Iterable[tuple[int, Path, Path, Path]],
    fps: float,
    skipped: list[Skipped],
    invalid_poses: InvalidPoses = "raise",
) -> list[FrameRecord]:
    """Read and validate one pose file per frame (ScanNet ``pose/N.txt``, 7-Scenes ``frame-N.pose.txt``).

    Args:
        root: The dataset folder, named in the error when no frame is kept.
        located: ``(index, color, depth, pose file)`` per frame, in order.
        fps: Frame rate for timestamps (``index / fps``).
        skipped: Where frames with a skipped pose are recorded.
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses (see :func:`accept_pose`).

    Frames whose pose file holds the lost-tracking marker (all ``-inf``) are skipped, recorded and counted in a
    logged warning; any other non-finite pose raises (see the module docstring).

    Returns:
        The frames with a valid pose.

    Raises:
        FileNotFoundError: A pose file is missing.
        DatasetError: A pose file is malformed, non-finite other than the marker, or not rigid (names the file
            and line), or no frame has a valid pose.
    """
    records = []
    lost = 0
    for index, color, depth, pose_path in located:
        pose = read_matrix_file(pose_path)
        if accept_pose(pose, str(pose_path), skipped, invalid_poses, lost_tracking_marker=True):
            records.append(FrameRecord(index, index / fps, color, depth, pose))
        elif is_lost_tracking_marker(pose):
            lost += 1
    if lost:
        logger.warning(
            "%s: skipped %d frame(s) whose pose file holds the lost-tracking marker (all -inf); the kept frames keep"
            " their source numbers",
            root,
            lost,
        )
    if not records:
        raise DatasetError(f"{root}: no frame with a valid pose ({len(skipped)} skipped)")
    return records
