"""NICE-SLAM rendered Replica: ``results/frame%06d.jpg``, ``results/depth%06d.png``, ``traj.txt``.

Line ``i`` of ``traj.txt`` (16 numbers, row-major camera-to-world) is the pose of frame ``i``. Depth is
16-bit with meters = value / 6553.5. Intrinsics come from ``cam_params.json`` (in the scene folder or its
parent, as NICE-SLAM keeps it), from the caller, or default to NICE-SLAM's Replica camera (1200x680,
f = 600, c = (599.5, 339.5)).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from o2vmap.datasets.base import Dataset, FrameRecord, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.images import SizeMismatch
from o2vmap.datasets.poses import InvalidPoses, accept_pose, read_pose_lines
from o2vmap.geometry import Intrinsics

FORMAT = "replica"
DEPTH_SCALE = 6553.5
DEFAULT_INTRINSICS = Intrinsics(1200, 680, 600.0, 600.0, 599.5, 339.5)
_FRAME = re.compile(r"^frame(\d+)\.(jpg|png)$")


def is_replica(root: Path) -> bool:
    """Whether ``root`` has ``traj.txt`` and a ``results/`` folder."""
    root = Path(root)
    return (root / "traj.txt").is_file() and (root / "results").is_dir()


def read_cam_params(path: Path) -> tuple[Intrinsics, float]:
    """Read NICE-SLAM's ``cam_params.json`` (``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``).

    Returns:
        ``(intrinsics, depth_scale)``.
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    camera = data.get("camera", data) if isinstance(data, dict) else None
    keys = ("w", "h", "fx", "fy", "cx", "cy")
    if not isinstance(camera, dict) or any(k not in camera for k in keys):
        raise DatasetError(f"{path}: expected {{'camera': {{{', '.join(keys)}, 'scale'}}}}")
    try:
        k = Intrinsics(camera["w"], camera["h"], camera["fx"], camera["fy"], camera["cx"], camera["cy"])
        scale = float(camera.get("scale", DEPTH_SCALE))
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: {exc}") from None
    return k, scale


def read_replica(
    root: Path | str,
    *,
    intrinsics: Intrinsics | None = None,
    depth_scale: float | None = None,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
    fps: float = 30.0,
) -> Dataset:
    """Open a NICE-SLAM Replica scene.

    Only poses with both images become frames; the rest are counted in ``notes`` (a trajectory may hold
    many more poses than the folder has images). Images with no pose line are skipped and reported.

    Args:
        root: The scene folder (``office0/``).
        intrinsics: Override ``cam_params.json``.
        depth_scale: Override the depth scale (default from ``cam_params.json``, else 6553.5).
        size_mismatch: Policy when color and depth differ in size.
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses; non-finite ones are always skipped.
        fps: Frame rate for timestamps (``index / fps``).

    Returns:
        The dataset.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Replica scene folder not found: {root}")
    results = root / "results"
    if not results.is_dir():
        raise FileNotFoundError(f"Replica scene folder {root} has no results/ folder")
    notes: list[str] = []
    scale = DEPTH_SCALE
    params = next((p for p in (root / "cam_params.json", root.parent / "cam_params.json") if p.is_file()), None)
    if params is not None:
        k_file, scale = read_cam_params(params)
        notes.append(f"intrinsics from {params}")
    else:
        k_file = DEFAULT_INTRINSICS
        if intrinsics is None:
            notes.append("no cam_params.json: using NICE-SLAM's Replica camera (1200x680, f = 600)")
    intrinsics = intrinsics or k_file
    scale = float(depth_scale) if depth_scale is not None else scale
    traj = root / "traj.txt"
    poses = read_pose_lines(traj)
    images = {int(m.group(1)): results / m.group(0) for p in results.iterdir() if (m := _FRAME.match(p.name))}
    skipped: list[Skipped] = []
    records: list[FrameRecord] = []
    without_images = []
    for index, (line, pose) in enumerate(poses):
        color = images.pop(index, None)
        depth = results / f"depth{index:06d}.png"
        if color is None or not depth.is_file():
            if color is not None:
                skipped.append(Skipped(str(color), f"no depth image {depth.name}"))
            without_images.append(index)
            continue
        if accept_pose(pose, f"{traj}:{line}", skipped, invalid_poses):
            records.append(FrameRecord(index, index / fps, color, depth, pose))
    for index, color in sorted(images.items()):
        skipped.append(Skipped(str(color), f"frame {index} has no pose line in {traj} ({len(poses)} lines)"))
    with_images = sorted(r.index for r in records)
    notes.append(
        f"{len(poses)} poses in traj.txt; {len(records)} with images ({_ranges(with_images)}),"
        f" {len(without_images)} without images (not frames)"
    )
    if not records:
        raise DatasetError(f"{root}: no pose line of {traj} has both results/frameNNNNNN and depthNNNNNN images")
    return Dataset(
        root,
        FORMAT,
        intrinsics,
        records,
        depth_scale=scale,
        size_mismatch=size_mismatch,
        skipped=skipped,
        notes=notes,
    )


def _ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"frames 0-2, 5"``."""
    if not values:
        return "none"
    parts = []
    start = prev = values[0]
    for v in values[1:] + [None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return "frames " + ", ".join(parts)
