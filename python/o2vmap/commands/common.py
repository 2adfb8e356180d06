"""Helpers shared by the run-folder subcommands: frame selections, loading a run for queries."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import numpy as np

_LOG = logging.getLogger(__name__)


class NoSegmenter:
    """Stands in for the segmenter of a run loaded only to answer queries (no segmentation model is built)."""

    name = "none"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Refuse: a loaded-for-queries mapper maps no new frames."""
        raise RuntimeError("this run was loaded for queries only; it cannot segment new frames")


def parse_frames(text: str | None) -> slice:
    """``"A:B:S"`` (Python slice syntax, each part optional; ``"A"`` alone means ``A:``) -> slice.

    Raises:
        ValueError: Not of that form, or a step < 1 (the message names ``--frames``).
    """
    if text is None or text.strip() == "":
        return slice(None)
    if not re.fullmatch(r"\s*-?\d*\s*(:\s*-?\d*\s*(:\s*\d*\s*)?)?", text):
        raise ValueError(f"--frames: expected A:B:S with integers (e.g. 0:100:2), got {text!r}")
    parts = [p.strip() for p in text.split(":")]
    nums = [int(p) if p else None for p in parts] + [None] * (3 - len(parts))
    if nums[2] is not None and nums[2] < 1:
        raise ValueError(f"--frames: step must be >= 1, got {nums[2]}")
    return slice(nums[0], nums[1], nums[2])


def load_run_for_queries(run_dir: Path) -> tuple[Any, Any]:
    """Load a run's mapper without building a segmentation model; ``(mapper, RunInfo)``."""
    from o2vmap.io.run_folder import load_mapper

    return load_mapper(run_dir, segmenter=NoSegmenter())


def open_run_dataset(info: Any) -> Any:
    """The dataset a run was mapped from (path and format from its manifest), all frames.

    Raises:
        ValueError: The run records no dataset, or it is no longer where it was.
    """
    from o2vmap.datasets import load

    ds = info.run.get("dataset")
    if not ds:
        raise ValueError(f"{info.path}: the run records no dataset (use --pose FILE)")
    path = Path(ds["path"])
    if not path.is_dir():
        raise ValueError(f"{info.path}: its dataset {path} is gone (use --pose FILE)")
    return load(path, format=ds.get("format"))


def run_poses(info: Any) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses of the frames a run has mapped, read from its dataset (no image is read).

    The run's frame selection (``run.dataset.frames``) is applied and cut at its ``position`` (the frames mapped so
    far), so an interrupted or resumed run gives only frames that were mapped. This is the one place that reads
    them (the agent tools and the viewer both use it); every way it can fail is handled here.

    Args:
        info: The run's :class:`o2vmap.io.run_folder.RunInfo`.

    Returns:
        ``(poses, frames)``: float64 ``(F, 4, 4)`` camera-to-world poses and int64 ``(F,)`` their source frame
        numbers (the ``first_frame`` / ``last_frame`` of instances count in these). Both are empty, with a logged
        warning saying why, when the run records no dataset, the dataset is gone or unreadable, or the manifest's
        selection or position is malformed.
    """
    empty = np.zeros((0, 4, 4)), np.zeros(0, np.int64)
    run = getattr(info, "run", None) or {}
    try:
        dataset = open_run_dataset(info)
        ds = run.get("dataset") or {}
        if not isinstance(ds, dict):
            raise ValueError(f"{info.path}: manifest run.dataset is not an object: {ds!r}")
        selected = dataset[parse_frames(ds.get("frames"))]
        position = run.get("position", getattr(info, "frames_added", None))
        count = len(selected) if position is None else int(position)
        if count < 0:
            raise ValueError(f"{info.path}: manifest run.position is negative: {count}")
        poses = np.asarray(selected.poses, np.float64).reshape(-1, 4, 4)[:count]
        frames = np.asarray(selected.indices, np.int64).reshape(-1)[:count]
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OSError) as exc:
        _LOG.warning("no recorded camera poses: %s", exc)
        return empty
    return poses, frames


def read_pose_file(path: Path) -> np.ndarray:
    """A 4x4 camera-to-world pose: 16 numbers (one line or four rows), or JSON ``[[...], ...]``.

    Raises:
        ValueError: Not 16 finite numbers (the message names ``--pose``).
    """
    if not path.is_file():
        raise FileNotFoundError(f"--pose: file not found: {path}")
    text = path.read_text(encoding="utf-8")
    try:
        values = np.asarray([float(x) for x in re.split(r"[\s,\[\]]+", text) if x], np.float64)
    except ValueError as exc:
        raise ValueError(f"--pose: {path}: not numbers ({exc})") from exc
    if values.size != 16 or not np.all(np.isfinite(values)):
        raise ValueError(f"--pose: {path}: expected 16 finite numbers (a 4x4 matrix), got {values.size}")
    return values.reshape(4, 4)
