"""Format auto-detection and the single entry point :func:`load`."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

from o2vmap.datasets.base import Dataset
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.nerfstudio import is_nerfstudio, read_nerfstudio
from o2vmap.datasets.o2v import is_o2v, read_o2v
from o2vmap.datasets.replica import is_replica, read_replica
from o2vmap.datasets.rosbag import is_rosbag, read_rosbag
from o2vmap.datasets.scannet import is_scannet, read_scannet
from o2vmap.datasets.sevenscenes import is_sevenscenes, read_sevenscenes
from o2vmap.datasets.tum import is_tum, read_tum

FORMATS: dict[str, tuple[Callable[[Path], bool], Callable[..., Dataset], str]] = {
    "o2v": (is_o2v, read_o2v, "intrinsics.json + poses.txt + rgb/ + depth/"),
    "replica": (is_replica, read_replica, "traj.txt + results/"),
    "scannet": (is_scannet, read_scannet, "color/ + depth/ + pose/"),
    "tum": (is_tum, read_tum, "rgb.txt + depth.txt + groundtruth.txt"),
    "sevenscenes": (is_sevenscenes, read_sevenscenes, "frame-XXXXXX.{color.jpg,depth.png,pose.txt}"),
    "nerfstudio": (is_nerfstudio, read_nerfstudio, "transforms.json"),
    "rosbag": (is_rosbag, read_rosbag, "a ROS 1 .bag, a ROS 2 bag folder (metadata.yaml) or a .db3 / .mcap file"),
}
"""Format name -> (detector, reader, what the detector looks for)."""


def detect_format(path: Path | str) -> str:
    """The format of a dataset folder (or bag file), from its contents.

    Args:
        path: The folder, or a ROS bag file.

    Returns:
        One of :data:`FORMATS`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DatasetError: No format, or more than one, matches (the message lists what each format needs).
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    found = [name for name, (detector, _, _) in FORMATS.items() if detector(root)]
    if len(found) == 1:
        return found[0]
    wanted = "; ".join(f"{name}: {what}" for name, (_, _, what) in FORMATS.items())
    if not found:
        raise DatasetError(f"{root}: cannot tell the dataset format (looked for {wanted}); pass format=")
    raise DatasetError(f"{root}: matches several formats {found}; pass format= to choose")


def load(path: Path | str, format: str | None = None, **options: Any) -> Dataset:
    """Open any supported RGB-D dataset folder or ROS bag.

    Args:
        path: The dataset folder (or bag file).
        format: ``"o2v"``, ``"replica"``, ``"scannet"``, ``"tum"``, ``"sevenscenes"``, ``"nerfstudio"`` or
            ``"rosbag"``; detected when None.
        **options: Passed to the reader (e.g. ``size_mismatch``, ``intrinsics``, ``invalid_poses``; a bag's
            ``color_topic``, ``pose_topic``, ...).

    Returns:
        A lazy :class:`~o2vmap.datasets.base.Dataset` (``len``, indexing, slicing, iteration, ``.intrinsics``,
        ``.format``).

    Raises:
        ValueError: An unknown format, or an option the format's reader does not take (names both).
    """
    name = detect_format(path) if format is None else format
    if name not in FORMATS:
        raise ValueError(f"format must be one of {sorted(FORMATS)}, got {format!r}")
    reader = FORMATS[name][1]
    accepted = [p.name for p in inspect.signature(reader).parameters.values() if p.kind is p.KEYWORD_ONLY]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(f"the {name} format takes no option {', '.join(unknown)} (it takes {', '.join(accepted)})")
    return reader(Path(path), **options)
