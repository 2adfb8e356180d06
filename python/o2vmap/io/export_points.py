"""The leaf-voxel point cloud of ``o2vmap export --points``: one binary PLY that Open3D, trimesh and CloudCompare read.

One vertex per leaf voxel centre, with these per-point properties (PLY types):

- ``x y z`` (float): the leaf centre, metres, in the run's world frame;
- ``instance`` (int): id of the retrieval-map instance the point belongs to, -1 = none;
- ``observed`` (uchar): 1 when the leaf ever received a language feature;
- ``label`` (int) and ``label_relevance`` (float): index of the best label of the label list (-1 = unobserved) and
  its relevance; the list is written as ``comment label <i> <name>`` header lines;
- with a query: ``relevance`` (float, in [0, 1]) and ``red green blue`` (uchar) its JET colormap.

Open3D's tensor reader (``o3d.t.io.read_point_cloud``) returns them as ``pcd.point[name]`` arrays of shape (N, 1)
(colors as ``pcd.point.colors``); trimesh (``trimesh.load``) as the structured array
``cloud.metadata["_ply_raw"]["vertex"]["data"]``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from o2vmap.io.ply import colormap, write_ply

POINT_COMMENT = "o2vmap leaf voxel centers"


def write_points_ply(
    path: str | os.PathLike[str],
    centers: npt.ArrayLike,
    instance: npt.ArrayLike,
    observed: npt.ArrayLike,
    labels: Sequence[str] = (),
    label: npt.ArrayLike | None = None,
    label_relevance: npt.ArrayLike | None = None,
    relevance: npt.ArrayLike | None = None,
) -> Path:
    """Write the point cloud described in the module docstring, atomically.

    Args:
        path: Destination ``.ply``.
        centers: ``(N, 3)`` leaf centres.
        instance: ``(N,)`` instance ids (-1 = none).
        observed: ``(N,)`` bool.
        labels: The label list (names); with ``label`` and ``label_relevance``.
        label: ``(N,)`` label index per point (-1 = unobserved), or None for no label properties.
        label_relevance: ``(N,)`` relevance of that label.
        relevance: ``(N,)`` relevance of a query in [0, 1], or None.

    Returns:
        The destination path.

    Raises:
        ValueError: Arrays of the wrong length, or ``label`` without ``label_relevance``.
    """
    props: dict[str, npt.ArrayLike] = {
        "instance": np.asarray(instance, np.int32),
        "observed": np.asarray(observed, bool).astype(np.uint8),
    }
    comments = [POINT_COMMENT]
    if label is not None:
        if label_relevance is None:
            raise ValueError("label_relevance: required with label")
        props["label"] = np.asarray(label, np.int32)
        props["label_relevance"] = np.asarray(label_relevance, np.float32)
        comments += [f"label {i} {name}" for i, name in enumerate(labels)]
    if relevance is not None:
        rel = np.asarray(relevance, np.float32)
        props["rgb"] = colormap(rel)
        props["relevance"] = rel
    return write_ply(path, centers, props, comment=comments)
