"""The map's labelled points and their transfer to ground-truth vertices (k nearest neighbours, majority class).

Labelled points (``source``):

- ``leaves`` (default): every leaf voxel that holds a language observation, sampled on a grid of the finest leaf
  side in the map (8 cm with 16 cm base voxels split once, 2 cm at the default split depth 3; the grid coarsens
  by factors of 2 beyond 5 million points): an unsplit leaf gives its cell centres, the finest child its own
  centre. The leaf is where o2vmap stores a feature, so each point carries exactly what the map
  answers there; it needs no field; and every part of the map weighs by its volume, not by how often it was split.
- ``centres``: one point per observed leaf, at its centre. Objects smaller than three leaves then lose every
  k = 5 vote to the bigger leaves around them (measured on the built-in scenes: 0.10 to 0.20 lower mIoU).
- ``surface``: the vertices of the field's marching-cubes mesh, each with the class of the leaf it lies in (needs a
  run mapped with the field; same classes, placed on the reconstructed surface).

A leaf's class is the argmax over the protocol's classes of the map's relevance to ``template.format(name)``
(:meth:`o2vmap.mapper.Mapper.voxel_relevance`'s LERF relevancy at the leaf's best scale per class); leaves never
observed get no class (-1) and are left out. A ground-truth vertex takes the majority class of its ``k`` nearest
labelled points (a KD-tree); ties go to the smallest class index (as ``torch.mode`` does in OVO's
``match_labels_to_vtx``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_TEMPLATE = "This is a photo of a {}"
"""OVO's prompt template (``OVO.classify_instances``), applied to each class name."""

DEFAULT_K = 5
"""Neighbours per ground-truth vertex (OVO's ``match_labels_to_vtx``)."""

POINT_SOURCES: tuple[str, ...] = ("leaves", "centres", "surface")
"""Where the labelled points come from (see the module docstring)."""


@dataclass(frozen=True)
class LabelledPoints:
    """Points of the map with a class each."""

    points: np.ndarray
    """float64 ``(N, 3)`` world positions."""
    labels: np.ndarray
    """int64 ``(N,)`` class index, -1 = no class (left out of the transfer)."""
    source: str
    """``leaves``, ``centres`` or ``surface``."""


def check_template(template: str) -> str:
    """The template if it has exactly one ``{}`` placeholder; ValueError naming ``template`` otherwise."""
    if not isinstance(template, str) or template.count("{}") != 1:
        raise ValueError(f"template: expected text with exactly one {{}} for the class name, got {template!r}")
    try:
        template.format("x")
    except (IndexError, KeyError, ValueError) as exc:
        raise ValueError(f"template: {template!r} does not format ({exc})") from None
    return template


def leaf_classes(
    mapper: Any, class_names: list[str] | tuple[str, ...], template: str = DEFAULT_TEMPLATE, chunk: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """The argmax class of every leaf of a mapper's map.

    Args:
        mapper: A :class:`o2vmap.mapper.Mapper` (e.g. loaded from a run folder).
        class_names: The protocol's classes.
        template: Prompt template (one ``{}``).
        chunk: Classes scored per call into the core (bounds memory at ``chunk x leaves`` floats).

    Returns:
        ``(leaf_ids, labels)``: int64 ``(L,)`` ascending leaf ids and int64 ``(L,)`` class, -1 = never observed.
    """
    template = check_template(template)
    if not class_names:
        raise ValueError("class_names: expected at least one class")
    if chunk < 1:
        raise ValueError(f"chunk: expected >= 1, got {chunk}")
    prompts = [template.format(n) for n in class_names]
    features = np.ascontiguousarray(mapper.text.encode_many(prompts), dtype=np.float32)
    negatives = np.ascontiguousarray(mapper.text.negative_features, dtype=np.float32)
    voxel_map = mapper.voxel_map
    leaf_ids: np.ndarray | None = None
    best = np.zeros(0)
    best_class = np.zeros(0, dtype=np.int64)
    observed = np.zeros(0, dtype=bool)
    for start in range(0, len(prompts), chunk):
        ids, rel, scale = voxel_map.relevance(features[start : start + chunk], negatives)
        ids = np.asarray(ids, dtype=np.int64)
        rel = np.asarray(rel, dtype=np.float64)
        if leaf_ids is None:
            leaf_ids = ids
            best = np.full(ids.size, -np.inf)
            best_class = np.full(ids.size, -1, dtype=np.int64)
            observed = np.zeros(ids.size, dtype=bool)
        elif not np.array_equal(ids, leaf_ids):  # pragma: no cover - the map does not change between calls
            raise RuntimeError("the map's leaves changed while it was being labelled")
        if ids.size == 0:
            continue
        top = np.argmax(rel, axis=0)
        top_value = rel[top, np.arange(ids.size)]
        better = top_value > best  # strict: a tie keeps the earlier (smaller) class index
        best = np.where(better, top_value, best)
        best_class = np.where(better, top + start, best_class)
        observed |= (np.asarray(scale) >= 0).any(axis=0)
    assert leaf_ids is not None
    order = np.argsort(leaf_ids, kind="stable")
    return leaf_ids[order], np.where(observed, best_class, -1)[order]


def labelled_points(
    mapper: Any,
    class_names: list[str] | tuple[str, ...],
    template: str = DEFAULT_TEMPLATE,
    source: str = "leaves",
) -> LabelledPoints:
    """The map's labelled points (see the module docstring).

    Args:
        mapper: A :class:`o2vmap.mapper.Mapper`.
        class_names: The protocol's classes.
        template: Prompt template.
        source: ``leaves``, ``centres`` or ``surface``.

    Raises:
        ValueError: Unknown ``source``, or ``surface`` on a run without a field.
    """
    if source not in POINT_SOURCES:
        raise ValueError(f"source: expected one of {', '.join(POINT_SOURCES)}, got {source!r}")
    leaf_ids, leaf_labels = leaf_classes(mapper, class_names, template)
    if source in ("leaves", "centres"):
        snap = mapper.leaf_snapshot()
        pos = np.searchsorted(leaf_ids, snap.leaf_ids)
        pos = np.clip(pos, 0, max(leaf_ids.size - 1, 0))
        labels = np.full(snap.leaf_ids.size, -1, dtype=np.int64)
        if leaf_ids.size:
            hit = leaf_ids[pos] == snap.leaf_ids
            labels[hit] = leaf_labels[pos[hit]]
        centres = np.asarray(snap.centers, dtype=np.float64)
        if source == "centres":
            return LabelledPoints(centres, labels, source)
        keep = labels >= 0
        points, cell_labels = leaf_cell_points(centres[keep], np.asarray(snap.sizes)[keep], labels[keep])
        return LabelledPoints(points, cell_labels, source)
    if getattr(mapper, "trainer", None) is None:
        raise ValueError("source: 'surface' needs a run mapped with the neural field (field.enabled = true)")
    mesh = mapper.mesh()
    vertices = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float32).reshape(-1, 3))
    leaf_of = np.asarray(mapper.voxel_map.leaf_of_points(vertices), dtype=np.int64)
    labels = np.full(vertices.shape[0], -1, dtype=np.int64)
    if leaf_ids.size and vertices.shape[0]:
        pos = np.clip(np.searchsorted(leaf_ids, leaf_of), 0, leaf_ids.size - 1)
        hit = (leaf_of >= 0) & (leaf_ids[pos] == leaf_of)
        labels[hit] = leaf_labels[pos[hit]]
    return LabelledPoints(vertices.astype(np.float64), labels, source)


def leaf_cell_points(
    centres: np.ndarray, sizes: np.ndarray, labels: np.ndarray, cell: float | None = None, max_points: int = 5_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Points on a grid of side ``cell`` filling each leaf (its cell centres), each with its leaf's label.

    Args:
        centres: ``(L, 3)`` leaf centres.
        sizes: ``(L,)`` leaf sides.
        labels: ``(L,)`` leaf labels.
        cell: Grid side; the smallest leaf side when None (then coarser if more than ``max_points`` points).
        max_points: Bound on the number of points (the cell grows by factors of 2 until it holds).

    Returns:
        ``(points (N, 3) float64, labels (N,) int64)``; a leaf of side ``s`` gives ``round(s / cell)^3`` points
        (at least 1).
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(sizes, dtype=np.float64).reshape(-1)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    if not c.shape[0] == s.size == lab.size:
        raise ValueError(f"centres {c.shape}, sizes {s.shape} and labels {lab.shape} must have one row per leaf")
    if s.size == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if np.any(s <= 0):
        raise ValueError("sizes: leaf sides must be positive")
    side = float(s.min()) if cell is None else float(cell)
    if not side > 0:
        raise ValueError(f"cell: expected > 0, got {cell}")
    sides, inverse = np.unique(s, return_inverse=True)

    def per_axis(step: float) -> np.ndarray:
        return np.maximum(1, np.rint(sides / step)).astype(np.int64)

    while cell is None and int((per_axis(side)[inverse] ** 3).sum()) > max_points:
        side *= 2.0
    counts = per_axis(side)
    points, out_labels = [], []
    for g, (size, n) in enumerate(zip(sides, counts, strict=True)):  # per distinct leaf side, not per leaf
        members = inverse == g
        grid = (np.arange(n) + 0.5) / n - 0.5
        offsets = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), axis=-1).reshape(-1, 3) * size
        points.append((c[members][:, None, :] + offsets[None, :, :]).reshape(-1, 3))
        out_labels.append(np.repeat(lab[members], offsets.shape[0]))
    return np.concatenate(points), np.concatenate(out_labels)


def majority_vote(neighbour_labels: np.ndarray) -> np.ndarray:
    """Row-wise most frequent value of ``(V, k)`` labels; ties go to the smallest value.

    Vectorised over rows (k x k comparisons per row, no Python loop over vertices).
    """
    lab = np.sort(np.asarray(neighbour_labels, dtype=np.int64), axis=1)
    if lab.ndim != 2 or lab.shape[1] < 1:
        raise ValueError(f"neighbour_labels: expected shape (V, k) with k >= 1, got {lab.shape}")
    counts = (lab[:, :, None] == lab[:, None, :]).sum(axis=2)  # (V, k): how often each entry occurs in its row
    first = np.argmax(counts, axis=1)  # first maximum of a sorted row = the smallest most frequent value
    return lab[np.arange(lab.shape[0]), first]


def transfer_labels(
    points: np.ndarray, labels: np.ndarray, vertices: np.ndarray, k: int = DEFAULT_K
) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's majority class among its ``k`` nearest labelled points.

    Args:
        points: ``(N, 3)`` labelled points.
        labels: int ``(N,)`` their classes; -1 (no class) points are left out.
        vertices: ``(V, 3)`` ground-truth vertices.
        k: Neighbours per vertex (``min(k, labelled points)`` when fewer).

    Returns:
        ``(pred, distance)``: int64 ``(V,)`` class per vertex and float64 ``(V,)`` distance to its nearest
        labelled point.

    Raises:
        ValueError: Bad shapes, ``k`` < 1, or no labelled point at all.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    verts = np.asarray(vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or lab.shape[0] != pts.shape[0]:
        raise ValueError(f"points {pts.shape} / labels {lab.shape}: expected (N, 3) and (N,)")
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {verts.shape}")
    if int(k) < 1:
        raise ValueError(f"k: expected >= 1, got {k}")
    keep = lab >= 0
    if not keep.any():
        raise ValueError("the map has no labelled point (no leaf holds a language observation)")
    pts, lab = pts[keep], lab[keep]
    kk = min(int(k), pts.shape[0])
    if verts.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    dist, idx = cKDTree(pts).query(verts, k=kk)
    dist = np.asarray(dist).reshape(verts.shape[0], kk)
    idx = np.asarray(idx).reshape(verts.shape[0], kk)
    return majority_vote(lab[idx]), dist[:, 0]
