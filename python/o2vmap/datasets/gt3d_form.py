"""The plain 3D ground-truth form of labelled points: file names and the writer.

``vertices.ply`` (binary little-endian PLY, float x, y, z per vertex, world frame), ``labels.txt`` (one integer
class index per line in vertex order, -1 = unlabelled) and ``classes.txt`` (line ``i`` = name of class ``i``).
``o2vmap eval-3d --protocol custom`` reads it (:mod:`o2vmap.eval.gt3d_custom`); ``o2vmap sim make`` writes it
into a scene's ``gt/`` (:mod:`o2vmap.datasets.sim_gt3d`). Each file is written atomically (a temporary file
renamed into place).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

VERTICES_FILE = "vertices.ply"
"""Vertex positions."""
LABELS_FILE = "labels.txt"
"""Class index per vertex."""
CLASSES_FILE = "classes.txt"
"""Class names."""


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_labelled_points(
    folder: str | os.PathLike[str],
    vertices: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    comment: str = "o2vmap 3D ground truth",
) -> tuple[Path, Path, Path]:
    """Write the three files of the form into ``folder`` (created).

    Args:
        folder: Destination folder.
        vertices: ``(V, 3)`` positions (stored as float32).
        labels: int ``(V,)`` class indices in ``[-1, len(class_names))``.
        class_names: Unique, non-empty names without line breaks.
        comment: PLY header comment (one line).

    Returns:
        The paths of ``vertices.ply``, ``labels.txt`` and ``classes.txt``.

    Raises:
        ValueError: Shapes, labels or names that do not fit (the message names the argument).
    """
    v = np.asarray(vertices, dtype=np.float32)
    lab = np.asarray(labels)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: not all coordinates are finite")
    if lab.shape != (v.shape[0],) or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels: expected {v.shape[0]} integers, got {lab.dtype} {lab.shape}")
    names = [str(n) for n in class_names]
    if any(not n.strip() or "\n" in n or "\r" in n for n in names) or len(set(names)) != len(names):
        raise ValueError(f"class_names: expected unique one-line non-empty names, got {names}")
    if lab.size and (lab.min() < -1 or lab.max() >= len(names)):
        raise ValueError(f"labels: expected class indices in [-1, {len(names)}), got [{lab.min()}, {lab.max()}]")
    if "\n" in comment or "\r" in comment:
        raise ValueError("comment: a PLY header comment cannot contain a line break")
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment {comment}\nelement vertex {v.shape[0]}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    paths = (root / VERTICES_FILE, root / LABELS_FILE, root / CLASSES_FILE)
    _atomic_write(paths[0], header.encode("ascii") + np.ascontiguousarray(v.astype("<f4")).tobytes())
    _atomic_write(paths[1], "".join(f"{int(x)}\n" for x in lab.tolist()).encode("ascii"))
    _atomic_write(paths[2], "".join(f"{n}\n" for n in names).encode("utf-8"))
    return paths
