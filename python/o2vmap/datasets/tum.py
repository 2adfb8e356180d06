"""TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` associated by timestamp.

Depth is 16-bit with meters = value / 5000. Ground truth lines are ``timestamp tx ty tz qx qy qz qw`` (camera
optical frame to world, which is the OpenCV convention). Each color image is paired with the nearest
depth image and the nearest ground-truth pose, each within ``max_difference`` seconds; unpaired color
images are skipped and reported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2vmap.datasets.base import Dataset, FrameRecord, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.images import SizeMismatch, image_size
from o2vmap.datasets.poses import InvalidPoses, accept_pose, quaternion_pose
from o2vmap.geometry import Intrinsics

FORMAT = "tum"
DEPTH_SCALE = 5000.0
CAMERAS = {
    "freiburg1": Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3),
    "freiburg2": Intrinsics(640, 480, 520.9, 521.0, 325.1, 249.7),
    "freiburg3": Intrinsics(640, 480, 535.4, 539.2, 320.1, 247.6),
}
"""The calibrated cameras of the TUM RGB-D benchmark (by the ``freiburgN`` part of the sequence name)."""
DEFAULT_INTRINSICS = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)


def is_tum(root: Path) -> bool:
    """Whether ``root`` has ``rgb.txt`` and ``depth.txt``."""
    root = Path(root)
    return (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()


def read_list(path: Path, columns: int) -> list[tuple[int, float, list[str]]]:
    """Read a TUM list file: ``timestamp value...`` per line, ``#`` comments.

    Args:
        path: The file.
        columns: Fields expected after the timestamp.

    Returns:
        ``(line number, timestamp, fields)`` per data line.

    Raises:
        FileNotFoundError: The file is missing.
        DatasetError: Wrong field count or a bad timestamp (names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TUM list file not found: {path}")
    out = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.replace(",", " ").split()
        if len(parts) != columns + 1:
            raise DatasetError(f"{path}:{number}: expected a timestamp and {columns} fields, got {len(parts)} fields")
        try:
            stamp = float(parts[0])
        except ValueError:
            raise DatasetError(f"{path}:{number}: bad timestamp {parts[0]!r}") from None
        out.append((number, stamp, parts[1:]))
    return out


def nearest(query: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query time, the position of the nearest reference time and the absolute difference.

    Args:
        query: (N,) times.
        reference: (M,) times, M >= 1 (sorted here).

    Returns:
        ``(positions into the unsorted reference, |differences|)``.
    """
    order = np.argsort(reference, kind="stable")
    ref = reference[order]
    hi = np.clip(np.searchsorted(ref, query), 1, len(ref) - 1) if len(ref) > 1 else np.zeros(len(query), int)
    lo = np.maximum(hi - 1, 0)
    pick = np.where(np.abs(ref[lo] - query) <= np.abs(ref[hi] - query), lo, hi)
    return order[pick], np.abs(ref[pick] - query)


def read_tum(
    root: Path | str,
    *,
    intrinsics: Intrinsics | None = None,
    max_difference: float = 0.02,
    depth_scale: float | None = None,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
) -> Dataset:
    """Open a TUM RGB-D sequence.

    Args:
        root: The sequence folder (``rgbd_dataset_freiburg1_xyz/``).
        intrinsics: Camera; by default chosen from ``freiburgN`` in the folder name.
        max_difference: Largest time difference (seconds) for pairing color with depth and with a pose.
        depth_scale: Stored depth units per meter, overriding the format's usual value.
        size_mismatch: Policy when color and depth differ in size.
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses; non-finite ones are always skipped.

    Returns:
        The dataset; frame ``index`` is the color image's position in ``rgb.txt``, ``timestamp`` its time.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"TUM sequence folder not found: {root}")
    rgb = read_list(root / "rgb.txt", 1)
    depth = read_list(root / "depth.txt", 1)
    gt_path = root / "groundtruth.txt"
    gt = read_list(gt_path, 7)
    if not rgb or not depth or not gt:
        empty = [n for n, lst in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)) if not lst]
        raise DatasetError(f"{root}: {', '.join(empty)} lists no entries")
    notes: list[str] = []
    if intrinsics is None:
        camera = next((name for name in CAMERAS if name in root.name), None)
        intrinsics = CAMERAS[camera] if camera else DEFAULT_INTRINSICS
        if camera is None:
            notes.append("folder name names no freiburgN camera: using the default 525/319.5/239.5 camera")
        first = root / rgb[0][2][0]
        w, h = image_size(first if size_mismatch != "resize_color" else root / depth[0][2][0])
        if (w, h) != (intrinsics.width, intrinsics.height):
            intrinsics = intrinsics.resized(w, h)
            notes.append(f"intrinsics scaled to the {w}x{h} images")
    rgb_t = np.array([t for _, t, _ in rgb])
    d_pos, d_dt = nearest(rgb_t, np.array([t for _, t, _ in depth]))
    g_pos, g_dt = nearest(rgb_t, np.array([t for _, t, _ in gt]))
    skipped: list[Skipped] = []
    records: list[FrameRecord] = []
    for i, (line, stamp, fields) in enumerate(rgb):
        source = f"{root / 'rgb.txt'}:{line}"
        if d_dt[i] > max_difference or g_dt[i] > max_difference:
            what = "depth image" if d_dt[i] > max_difference else "ground-truth pose"
            dt = d_dt[i] if what == "depth image" else g_dt[i]
            skipped.append(Skipped(source, f"no {what} within {max_difference} s (nearest {dt:.3f} s away)"))
            continue
        g_line, _, g_fields = gt[g_pos[i]]
        try:
            values = np.array([float(v) for v in g_fields])
        except ValueError:
            raise DatasetError(f"{gt_path}:{g_line}: cannot parse pose numbers {' '.join(g_fields)!r}") from None
        pose = quaternion_pose(values[:3], values[3:])
        if not accept_pose(pose, f"{gt_path}:{g_line}", skipped, invalid_poses):
            continue
        color = root / fields[0]
        depth_file = root / depth[d_pos[i]][2][0]
        if not color.is_file() or not depth_file.is_file():
            missing = color if not color.is_file() else depth_file
            skipped.append(Skipped(source, f"missing file {missing}"))
            continue
        records.append(FrameRecord(i, stamp, color, depth_file, pose))
    if not records:
        raise DatasetError(f"{root}: no color image could be paired with depth and a pose ({len(skipped)} skipped)")
    return Dataset(
        root,
        FORMAT,
        intrinsics,
        records,
        depth_scale=DEPTH_SCALE if depth_scale is None else float(depth_scale),
        size_mismatch=size_mismatch,
        skipped=skipped,
        notes=notes,
    )
