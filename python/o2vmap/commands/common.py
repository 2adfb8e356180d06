"""Argument parsing shared by the run-folder subcommands (run folders themselves: :mod:`o2vmap.io`)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np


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
