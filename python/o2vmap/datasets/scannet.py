"""ScanNet exported frames: ``color/N.jpg``, ``depth/N.png`` (mm), ``pose/N.txt``, ``intrinsic/*.txt``.

Poses of lost tracking are stored as ``-inf`` matrices; those frames are skipped and reported. Color
(1296x968) and depth (640x480) differ in size in raw exports, so ``size_mismatch`` must say how to
reconcile them: the intrinsics follow (``intrinsic_depth.txt`` for ``"resize_color"``,
``intrinsic_color.txt`` for ``"resize_depth"``).
"""

from __future__ import annotations

import re
from pathlib import Path

from o2vmap.datasets.base import Dataset, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.images import SizeMismatch, image_size
from o2vmap.datasets.poses import InvalidPoses, read_matrix_file, records_from_pose_files
from o2vmap.geometry import Intrinsics

FORMAT = "scannet"
DEPTH_SCALE = 1000.0
_NUMBER = re.compile(r"^(\d+)\.(jpg|png|txt)$")


def is_scannet(root: Path) -> bool:
    """Whether ``root`` has ``color/``, ``depth/`` and ``pose/`` folders."""
    root = Path(root)
    return all((root / sub).is_dir() for sub in ("color", "depth", "pose"))


def _numbered(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        m = _NUMBER.match(p.name)
        if m and p.suffix in suffixes:
            out.setdefault(int(m.group(1)), p)
    return out


def read_scannet(
    root: Path | str,
    *,
    intrinsics: Intrinsics | None = None,
    depth_scale: float | None = None,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
    fps: float = 30.0,
) -> Dataset:
    """Open an exported ScanNet scene.

    Args:
        root: The scene folder (``scene0000_00/``).
        intrinsics: Override the ``intrinsic/`` files.
        depth_scale: Stored depth units per meter, overriding the format's usual value.
        size_mismatch: Policy when color and depth differ in size (raw exports need one of the resize modes).
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses; non-finite (``-inf``) ones are
            always skipped.
        fps: Frame rate for timestamps (``index / fps``).

    Returns:
        The dataset.

    Raises:
        DatasetError: Color and depth differ in size and ``size_mismatch == "reject"`` (said when opening).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ScanNet scene folder not found: {root}")
    for sub in ("color", "depth", "pose"):
        if not (root / sub).is_dir():
            raise FileNotFoundError(f"ScanNet scene folder {root} has no {sub}/ folder")
    colors = _numbered(root / "color", (".jpg", ".png"))
    depths = _numbered(root / "depth", (".png",))
    poses = _numbered(root / "pose", (".txt",))
    skipped: list[Skipped] = []
    located = []
    for index in sorted(set(colors) | set(depths) | set(poses)):
        have = {"color": colors.get(index), "depth": depths.get(index), "pose": poses.get(index)}
        missing = [k for k, v in have.items() if v is None]
        if missing:
            present = next(v for v in have.values() if v is not None)
            skipped.append(Skipped(str(present), f"frame {index} has no {'/'.join(missing)} file"))
            continue
        located.append((index, have["color"], have["depth"], have["pose"]))
    if not located:
        raise DatasetError(f"{root}: no frame has color, depth and pose files")
    color_size = image_size(located[0][1])
    depth_size = image_size(located[0][2])
    if color_size != depth_size and size_mismatch == "reject":
        raise DatasetError(
            f"{located[0][1]}: color is {color_size[0]}x{color_size[1]} but depth is"
            f" {depth_size[0]}x{depth_size[1]}; pass size_mismatch='resize_color' (to the depth size, with"
            " intrinsic_depth.txt) or 'resize_depth' (nearest, with intrinsic_color.txt)"
        )
    if intrinsics is None:
        use_color = size_mismatch == "resize_depth" and color_size != depth_size
        name = "intrinsic_color.txt" if use_color else "intrinsic_depth.txt"
        size = color_size if use_color else depth_size
        k_path = root / "intrinsic" / name
        intrinsics = Intrinsics.from_matrix(read_matrix_file(k_path), *size)
    records = records_from_pose_files(root, located, fps, skipped, invalid_poses)
    return Dataset(
        root,
        FORMAT,
        intrinsics,
        records,
        depth_scale=DEPTH_SCALE if depth_scale is None else float(depth_scale),
        size_mismatch=size_mismatch,
        skipped=skipped,
    )
