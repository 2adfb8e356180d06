"""What the viewer shows of a run, as plain numpy arrays, and its recoloring by a text query's relevance.

Leaf points and their colors, instance boxes, the camera trajectory and the field's mesh.

Nothing here imports viser, so the viewer's logic is testable without a browser.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from o2vmap.io.ply import colormap
from o2vmap.io.run_access import run_poses

# the 12 edges of a box as pairs of corner indices; corner k takes the upper bound on axis j where bit j of k is set
_EDGES = np.array(
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)], np.int64
)
_CORNER_BITS = ((np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1).astype(bool)  # (8, 3)


@dataclass
class SceneData:
    """A run's map as arrays (world frame, meters)."""

    leaf_ids: npt.NDArray[np.int64]
    """``(N,)`` leaf node ids, ascending."""
    points: npt.NDArray[np.float32]
    """``(N, 3)`` leaf voxel centers."""
    colors: npt.NDArray[np.uint8]
    """``(N, 3)`` RGB of each leaf: the field's color at its center, or gray by height without a field."""
    color_source: str
    """Where :attr:`colors` come from: ``"field"`` or ``"height"``."""
    point_size: float
    """Side of the smallest leaf voxel (a good point size)."""
    instance_ids: npt.NDArray[np.int64]
    """``(I,)`` instance ids of the retrieval map."""
    box_min: npt.NDArray[np.float32]
    """``(I, 3)`` lower corners of the instance boxes."""
    box_max: npt.NDArray[np.float32]
    """``(I, 3)`` upper corners."""
    centroids: npt.NDArray[np.float32]
    """``(I, 3)`` instance centroids."""
    poses: npt.NDArray[np.float64]
    """``(F, 4, 4)`` camera-to-world poses of the frames mapped so far (OpenCV camera); empty when unknown."""
    intrinsics: dict[str, float] = field(default_factory=dict)
    """The run's ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy`` (empty when not recorded)."""
    up: npt.NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    """Unit world up direction (estimated from the cameras, +z without them)."""
    mesh_vertices: npt.NDArray[np.float32] | None = None
    """``(V, 3)`` vertices of the field's mesh, or None (no field, or not extracted)."""
    mesh_faces: npt.NDArray[np.int32] | None = None
    """``(F, 3)`` triangles of the mesh."""
    mesh_colors: npt.NDArray[np.uint8] | None = None
    """``(V, 3)`` RGB of the mesh (the field's color)."""
    mesh_leaves: npt.NDArray[np.int64] | None = None
    """``(V,)`` leaf id holding each mesh vertex (-1: none), for recoloring by relevance."""

    @property
    def box_edges(self) -> npt.NDArray[np.float32]:
        """``(I * 12, 2, 3)`` the 12 edges of every instance box, as line segments."""
        return box_edges(self.box_min, self.box_max)


@dataclass
class QueryView:
    """The answer to one text query, ready to draw."""

    text: str
    """The query."""
    hits: list[Any]
    """The best instances (:class:`o2vmap.semantic.queries.InstanceHit`), best first."""
    relevance: npt.NDArray[np.float32]
    """``(N,)`` LERF relevancy of each leaf point of the scene (0 = never observed, 0.5 = no better than the
    canonical negatives)."""
    point_colors: npt.NDArray[np.uint8]
    """``(N, 3)`` the points colored by :func:`relevance_colors`."""
    mesh_colors: npt.NDArray[np.uint8] | None
    """``(V, 3)`` the mesh colored the same way (None without a mesh)."""

    @property
    def top(self) -> Any:
        """The best instance, or None when the map has none."""
        return self.hits[0] if self.hits else None


def box_edges(box_min: npt.ArrayLike, box_max: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Line segments of axis-aligned boxes.

    Args:
        box_min: ``(I, 3)`` lower corners.
        box_max: ``(I, 3)`` upper corners.

    Returns:
        ``(I * 12, 2, 3)`` float32 segment end points, the 12 edges of box ``i`` at rows ``12 i ... 12 i + 11``.

    Raises:
        ValueError: The corner arrays are not both ``(I, 3)``.
    """
    lo, hi = np.asarray(box_min, np.float32), np.asarray(box_max, np.float32)
    if lo.ndim != 2 or lo.shape[1] != 3 or lo.shape != hi.shape:
        raise ValueError(f"box_min, box_max: expected two (I, 3) arrays, got {lo.shape} and {hi.shape}")
    corners = np.where(_CORNER_BITS[None], hi[:, None, :], lo[:, None, :])  # (I, 8, 3)
    return np.ascontiguousarray(corners[:, _EDGES].reshape(-1, 2, 3))


def relevance_at(leaf_ids: npt.ArrayLike, relevance: npt.ArrayLike, leaves: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Relevance of given leaves from a ``(leaf_ids, relevance)`` table (0 for -1 and unknown leaves).

    The one lookup of a :meth:`~o2vmap.mapper.Mapper.voxel_relevance` answer by leaf id (the viewer's points and
    mesh, ``o2vmap export``'s points and mesh vertices); vectorised (sort, then binary search).

    Args:
        leaf_ids: ``(L,)`` leaf ids of the table (any order).
        relevance: ``(L,)`` their relevance.
        leaves: ``(M,)`` leaf ids to look up.

    Returns:
        ``(M,)`` float32.
    """
    ids, rel = np.asarray(leaf_ids, np.int64), np.asarray(relevance, np.float32)
    want = np.asarray(leaves, np.int64).reshape(-1)
    out = np.zeros(want.shape[0], np.float32)
    if ids.size == 0 or want.size == 0:
        return out
    order = np.argsort(ids, kind="stable")
    ids, rel = ids[order], rel[order]
    pos = np.clip(np.searchsorted(ids, want), 0, ids.size - 1)
    ok = (want >= 0) & (ids[pos] == want)
    out[ok] = rel[pos[ok]]
    return out


def relevance_colors(relevance: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """JET colors of relevancies, stretched so that 0.5 (no better than the negatives) is blue and the best is red.

    Args:
        relevance: ``(N,)`` LERF relevancies in ``[0, 1]``.

    Returns:
        ``(N, 3)`` RGB uint8.
    """
    rel = np.nan_to_num(np.asarray(relevance, np.float32).ravel())
    if rel.size == 0:
        return np.zeros((0, 3), np.uint8)
    top = float(rel.max())
    return colormap(np.clip((rel - 0.5) / max(top - 0.5, 1e-6), 0.0, 1.0))


def height_colors(points: npt.ArrayLike, up: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Gray levels by height along ``up`` (dark low, light high), for maps without a color field."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros((0, 3), np.uint8)
    h = p @ np.asarray(up, np.float32)
    span = max(float(h.max() - h.min()), 1e-6)
    gray = (70.0 + 170.0 * (h - h.min()) / span).round().astype(np.uint8)
    return np.repeat(gray[:, None], 3, axis=1)


def estimate_up(poses: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """World up from OpenCV camera poses (mean of the cameras' -y axes), snapped to the nearest +-axis.

    Args:
        poses: ``(F, 4, 4)`` camera-to-world poses.

    Returns:
        A unit axis vector; +z when there are no poses.
    """
    p = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    up = np.array([0.0, 0.0, 1.0])
    if p.shape[0] == 0:
        return up
    mean = -p[:, :3, 1].mean(axis=0)
    if not np.all(np.isfinite(mean)) or np.linalg.norm(mean) < 1e-9:
        return up
    axis = int(np.argmax(np.abs(mean)))
    out = np.zeros(3)
    out[axis] = np.sign(mean[axis])
    return out


def leaf_points(voxel_map: Any) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The leaf voxels of a core map: ``(leaf_ids (N,) ascending, centers (N, 3), sizes (N,))``."""
    leaf_ids = np.asarray(voxel_map.leaf_ids(), np.int64)
    if leaf_ids.size == 0:
        return leaf_ids, np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    all_centers, all_sizes, *_ = voxel_map.nodes()
    return leaf_ids, np.asarray(all_centers[leaf_ids], np.float32), np.asarray(all_sizes[leaf_ids], np.float32)


def map_colors(mapper: Any, points: npt.ArrayLike, up: npt.ArrayLike) -> tuple[npt.NDArray[np.uint8], str]:
    """Colors of map points: the field's color when the mapper has a field, else gray by height.

    Returns:
        ``((N, 3) RGB uint8, "field" or "height")``.
    """
    if mapper.trainer is not None:
        return mapper.field_colors(points), "field"
    return height_colors(points, up), "height"


def build_scene_data(mapper: Any, info: Any = None, *, with_mesh: bool = True, with_field: bool = True) -> SceneData:
    """Gather what the viewer draws from a loaded run.

    Args:
        mapper: A :class:`o2vmap.mapper.Mapper` (e.g. from :func:`o2vmap.io.run_access.load_run_for_queries`).
        info: Its :class:`~o2vmap.io.run_folder.RunInfo` (camera trajectory and intrinsics); None for none.
        with_mesh: Extract the field's mesh (marching cubes) when the run has a field.
        with_field: Color the points by the field (building it: seconds for torch); False: gray by height and no
            mesh, for a viewer that serves at once and adds the field's part later (:func:`field_part`).

    Returns:
        The scene's arrays.
    """
    vmap = mapper.map
    leaf_ids, centers, sizes = leaf_points(vmap)
    poses = run_poses(info)[0] if info is not None else np.zeros((0, 4, 4))
    up = estimate_up(poses)
    if with_field:
        colors, source = map_colors(mapper, centers, up)
    else:
        colors, source = height_colors(centers, up), "height"
    table = vmap.instances()
    scene = SceneData(
        leaf_ids=leaf_ids,
        points=centers,
        colors=colors,
        color_source=source,
        point_size=float(sizes.min()) if sizes.size else float(vmap.voxel_size),
        instance_ids=np.asarray(table["ids"], np.int64),
        box_min=np.asarray(table["extent_min"], np.float32).reshape(-1, 3),
        box_max=np.asarray(table["extent_max"], np.float32).reshape(-1, 3),
        centroids=np.asarray(table["centroids"], np.float32).reshape(-1, 3),
        poses=poses,
        intrinsics=dict((info.run.get("intrinsics") or {}) if info is not None else {}),
        up=up,
    )
    if with_field and with_mesh:
        add_mesh(mapper, scene)
    return scene


def add_mesh(mapper: Any, scene: SceneData) -> bool:
    """Extract the field's mesh into ``scene`` (vertices, faces, colors, the leaf of each vertex).

    Returns:
        Whether a mesh was added (False without a field, or when no surface crosses the level).
    """
    if mapper.trainer is None:
        return False
    mesh = mapper.mesh()
    if not len(mesh.vertices):
        return False
    leaves = np.asarray(mapper.map.leaf_of_points(np.ascontiguousarray(mesh.vertices, np.float32)))
    scene.mesh_vertices, scene.mesh_faces, scene.mesh_colors = mesh.vertices, mesh.faces, mesh.colors
    scene.mesh_leaves = leaves
    return True


def query_view(mapper: Any, scene: SceneData, text: str, top_k: int = 5) -> QueryView:
    """Answer a query on a scene: the best instances and the points (and mesh) colored by relevance.

    Args:
        mapper: The mapper the scene was built from.
        scene: Its :class:`SceneData`.
        text: The query.
        top_k: How many instances to list.

    Returns:
        The query's view.

    Raises:
        ValueError: An empty query or ``top_k`` < 1 (the message names it).
    """
    if not text.strip():
        raise ValueError("text: the query is empty")
    if top_k < 1:
        raise ValueError(f"top_k: expected >= 1, got {top_k}")
    hits = mapper.query(text, top_k=top_k)
    leaf_ids, rel, _ = mapper.voxel_relevance(text)
    point_rel = relevance_at(leaf_ids, rel, scene.leaf_ids)
    mesh_colors = None
    if scene.mesh_leaves is not None:
        mesh_rel = relevance_at(leaf_ids, rel, scene.mesh_leaves)
        stretched = relevance_colors(np.concatenate([point_rel, mesh_rel]))  # one scale for points and mesh
        point_colors, mesh_colors = stretched[: point_rel.size], stretched[point_rel.size :]
    else:
        point_colors = relevance_colors(point_rel)
    return QueryView(text, list(hits), point_rel, point_colors, mesh_colors)


def hits_markdown(view: QueryView | None) -> str:
    """The GUI's result panel: the top instance and a table of the best instances (id, score, centroid).

    Args:
        view: A query's view, or None before any query.

    Returns:
        Markdown text.
    """
    if view is None:
        return "Type a query above: the map is recolored by relevance and the best instances are listed here."
    quoted = view.text.replace("`", "'")
    if not view.hits:
        return f"Query `{quoted}`: the map has no instances."
    top = view.top
    lines = [
        f"Query `{quoted}`",
        "",
        f"Top instance: **{top.id}** (score {top.score:.3f})",
        "",
        "| rank | id | score | centroid (m) |",
        "|---:|---:|---:|:---|",
    ]
    for rank, hit in enumerate(view.hits, start=1):
        c = ", ".join(f"{x:+.2f}" for x in np.asarray(hit.centroid, np.float64))
        lines.append(f"| {rank} | {hit.id} | {hit.score:.3f} | ({c}) |")
    return "\n".join(lines)
