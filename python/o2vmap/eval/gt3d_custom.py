"""The plain custom ground-truth form, for any labelled point set (what ``o2vmap sim make`` writes into ``gt/``).

- vertices: a PLY with x, y, z per vertex, in the run's world frame (any PLY encoding; other properties ignored);
- labels: text, one integer class index per line in vertex order, -1 = unlabelled;
- classes: text, line ``i`` = the name of class ``i`` (also its prompt, through the template).

A folder holding ``vertices.ply``, ``labels.txt`` and ``classes.txt`` (the simulator's ``gt/``) can be named
instead of the three files.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from o2vmap.datasets.gt3d_form import CLASSES_FILE, LABELS_FILE, VERTICES_FILE
from o2vmap.eval.classes3d import custom_protocol
from o2vmap.eval.gt3d import (
    GroundTruth3D,
    labels_for_vertices,
    ply_vertices,
    read_int_lines,
    read_name_lines,
    read_ply,
)


def custom_paths(
    folder: str | os.PathLike[str] | None,
    vertices: str | os.PathLike[str] | None = None,
    labels: str | os.PathLike[str] | None = None,
    classes: str | os.PathLike[str] | None = None,
) -> tuple[Path, Path, Path]:
    """The three files: each given one, else the folder's file of the standard name.

    Raises:
        ValueError: A file is neither given nor found through a folder (names the argument).
    """
    base = None if folder is None else Path(folder)
    if base is not None and not base.is_dir():
        raise ValueError(
            f"--gt: for the custom protocol, expected a folder with {VERTICES_FILE}, {LABELS_FILE} and "
            f"{CLASSES_FILE}, got {base}"
        )
    out = []
    for given, name, flag in (
        (vertices, VERTICES_FILE, "--gt-vertices"),
        (labels, LABELS_FILE, "--gt-labels"),
        (classes, CLASSES_FILE, "--classes"),
    ):
        if given is not None:
            out.append(Path(given))
        elif base is not None:
            out.append(base / name)
        else:
            raise ValueError(f"{flag}: required for the custom protocol (or --gt FOLDER holding {name})")
    return out[0], out[1], out[2]


def read_custom_gt(
    vertices: str | os.PathLike[str], labels: str | os.PathLike[str], classes: str | os.PathLike[str]
) -> GroundTruth3D:
    """Read the custom form (see the module docstring).

    Raises:
        FileNotFoundError: A file is missing.
        ValueError: Counts that do not match, a label outside ``[-1, classes)``, repeated class names.
    """
    names = read_name_lines(classes, "--classes")
    try:
        protocol = custom_protocol(names, source=str(classes))
    except ValueError as exc:
        raise ValueError(f"--classes: {classes}: {exc}") from None
    verts = ply_vertices(read_ply(vertices, "--gt-vertices"))
    lab = read_int_lines(labels, "--gt-labels")
    labels_for_vertices(lab, verts, "--gt-labels", labels)
    bad = (lab < -1) | (lab >= len(names))
    if bad.any():
        first = int(np.argmax(bad))
        raise ValueError(
            f"--gt-labels: {labels}:{first + 1}: class index {lab[first]} outside [-1, {len(names)}) "
            f"({len(names)} classes in {classes})"
        )
    return GroundTruth3D(verts, lab, protocol, files=(str(vertices), str(labels), str(classes)))
