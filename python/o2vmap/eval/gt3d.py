"""Ground truth of the 3D protocol: labelled vertices, and the small readers every dataset reader shares.

A :class:`GroundTruth3D` is a set of vertices in the run's world frame with one protocol class each (-1 =
ignored). The dataset readers (:mod:`~o2vmap.eval.gt3d_replica`, :mod:`~o2vmap.eval.gt3d_scannet`,
:mod:`~o2vmap.eval.gt3d_custom`) produce it; PLY files are read by :mod:`o2vmap.io.ply_read` (ASCII and binary).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.eval.classes3d import Protocol3D
from o2vmap.io.ply_read import PlyData, PlyError
from o2vmap.io.ply_read import read_ply as read_ply_file


@dataclass(frozen=True)
class GroundTruth3D:
    """Labelled ground-truth vertices of one scene."""

    vertices: np.ndarray
    """float64 ``(V, 3)`` positions in the run's world frame."""
    labels: np.ndarray
    """int64 ``(V,)`` protocol class index, -1 = ignored (unlabelled, ambiguous, or a class not scored)."""
    protocol: Protocol3D
    """The classes the labels index."""
    files: tuple[str, ...] = ()
    """The files read."""
    notes: dict[str, Any] = field(default_factory=dict)
    """Reader facts recorded in the report (e.g. ambiguous vertices dropped)."""

    def __post_init__(self) -> None:
        """Check shapes and ranges (ValueError)."""
        v, lab = self.vertices, self.labels
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
        if lab.shape != (v.shape[0],):
            raise ValueError(f"labels: expected {v.shape[0]} labels (one per vertex), got shape {lab.shape}")
        if lab.size and (lab.min() < -1 or lab.max() >= self.protocol.num_classes):
            raise ValueError(
                f"labels: class indices must lie in [-1, {self.protocol.num_classes}), got [{lab.min()}, {lab.max()}]"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices: not all coordinates are finite")


def read_ply(path: str | os.PathLike[str], what: str) -> PlyData:
    """A parsed PLY file with a ``vertex`` element holding x, y, z.

    Args:
        path: The file.
        what: The argument or role named in errors (e.g. ``--gt-vertices``).

    Raises:
        FileNotFoundError: No such file.
        ValueError: Not a readable PLY, or without a ``vertex`` element with x, y, z.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: file not found: {p}")
    try:
        data = read_ply_file(p)
    except PlyError as exc:
        raise ValueError(f"{what}: not a readable PLY file: {exc}") from None
    if "vertex" not in data:
        raise ValueError(f"{what}: {p}: no 'vertex' element (found {list(data.elements)})")
    props = {q.name for q in data["vertex"].properties}
    if not {"x", "y", "z"} <= props:
        raise ValueError(f"{what}: {p}: vertices need x, y, z properties (found {sorted(props)})")
    return data


def ply_vertices(data: PlyData) -> np.ndarray:
    """float64 ``(V, 3)`` x, y, z of a parsed PLY's vertices."""
    v = data["vertex"]
    return np.stack([np.asarray(v[c], dtype=np.float64).reshape(-1) for c in ("x", "y", "z")], axis=1)


def read_int_lines(path: str | os.PathLike[str], what: str) -> np.ndarray:
    """One integer per line (blank lines at the end allowed) -> int64 array.

    Raises:
        FileNotFoundError: No such file.
        ValueError: A line that is not an integer (the message names the line).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: file not found: {p}")
    lines = p.read_text(encoding="utf-8").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    out = np.empty(len(lines), dtype=np.int64)
    for i, line in enumerate(lines):
        try:
            out[i] = int(line.strip())
        except ValueError:
            raise ValueError(f"{what}: {p}:{i + 1}: expected one integer per line, got {line!r}") from None
    return out


def read_name_lines(path: str | os.PathLike[str], what: str) -> list[str]:
    """One class name per line (surrounding spaces stripped; blank lines at the end allowed).

    Raises:
        FileNotFoundError: No such file.
        ValueError: An empty name inside the list, or no name at all.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: file not found: {p}")
    lines = [line.strip() for line in p.read_text(encoding="utf-8").splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise ValueError(f"{what}: {p}: no class names")
    for i, name in enumerate(lines):
        if not name:
            raise ValueError(f"{what}: {p}:{i + 1}: empty class name")
    return lines


def labels_for_vertices(labels: np.ndarray, vertices: np.ndarray, what: str, path: str | os.PathLike[str]) -> None:
    """ValueError naming ``what`` unless there is exactly one label per vertex."""
    if labels.shape[0] != vertices.shape[0]:
        raise ValueError(
            f"{what}: {path} has {labels.shape[0]} labels for {vertices.shape[0]} vertices (one per vertex, in order)"
        )
