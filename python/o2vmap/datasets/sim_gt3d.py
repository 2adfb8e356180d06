"""3D ground truth of a simulated scene: points sampled on each object's surface, with its class.

Each object is rendered alone (every other body moved 1 km away for the moment, then put back exactly) from
:data:`VIEWS` directions spread evenly over a sphere around it (a Fibonacci lattice), by the same TinyRenderer
camera model as the scene's frames (:func:`o2vmap.datasets.sim.projection_matrix`, exact pixel rays). Every pixel
that sees the object is back-projected to a world point; the points of one object are thinned to one per cell of
a :data:`SPACING` grid (the first point of each cell, so every kept point lies on the rendered surface). The
result covers every part of the object's outer surface that some direction sees, whether or not the scene's
camera path does, in the scene's world frame.

:func:`write_sim_gt3d` stores it in the plain custom form (:mod:`o2vmap.datasets.gt3d_form`): class ``i`` is the
``i``-th of the sorted class names of the scene's objects; walls, floor and ceiling (labelled in the frames when
the scene labels its room, see :attr:`~o2vmap.datasets.sim_scenes.SceneSpec.room_classes`) are not sampled. Same scene and seed give the same points.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from o2vmap.datasets.gt3d_form import write_labelled_points
from o2vmap.datasets.sim_camera import FAR, NEAR, camera_intrinsics, linearize_depth, projection_matrix
from o2vmap.geometry import Intrinsics, look_at

if TYPE_CHECKING:
    from o2vmap.datasets.sim import Simulator

SPACING = 0.015
"""Grid cell (m) the surface points are thinned to: about one point per 1.5 cm of surface."""
VIEWS = 20
"""Render directions per object."""
FOV_DEG = 60.0
"""Field of view of the sampling camera (square image)."""
_MIN_SIDE, _MAX_SIDE = 48, 400
_AWAY = np.array([0.0, 0.0, 1000.0])
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def sphere_directions(count: int) -> np.ndarray:
    """``count`` unit vectors spread evenly over the sphere (Fibonacci lattice), float64 ``(count, 3)``."""
    if count < 1:
        raise ValueError(f"count: expected >= 1, got {count}")
    i = np.arange(count, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@contextmanager
def _alone(sim: Simulator, bodies: Sequence[int]) -> Iterator[None]:
    """Move every body but ``bodies`` far away for the duration, then restore their exact poses."""
    p, c = sim._p, sim._client
    keep = {int(b) for b in bodies}
    others = [p.getBodyUniqueId(i, physicsClientId=c) for i in range(p.getNumBodies(physicsClientId=c))]
    others = [b for b in others if b not in keep]
    saved = {b: p.getBasePositionAndOrientation(b, physicsClientId=c) for b in others}
    try:
        for b, (pos, orn) in saved.items():
            p.resetBasePositionAndOrientation(b, (np.asarray(pos) + _AWAY).tolist(), orn, physicsClientId=c)
        yield
    finally:
        for b, (pos, orn) in saved.items():
            p.resetBasePositionAndOrientation(b, pos, orn, physicsClientId=c)


def _render_points(sim: Simulator, pose: np.ndarray, k: Intrinsics, bodies: set[int]) -> np.ndarray:
    """World points of the pixels that see one of ``bodies`` from a camera-to-world pose (OpenCV)."""
    p, c = sim._p, sim._client
    view = np.linalg.inv(pose @ _GL_FROM_CV)
    _, _, _, zbuffer, seg = p.getCameraImage(
        k.width,
        k.height,
        viewMatrix=view.T.reshape(-1).tolist(),
        projectionMatrix=projection_matrix(k, NEAR, FAR).T.reshape(-1).tolist(),
        renderer=p.ER_TINY_RENDERER,
        shadow=0,
        physicsClientId=c,
    )
    zb = np.reshape(np.asarray(zbuffer, dtype=np.float64), (k.height, k.width))
    seg = np.reshape(np.asarray(seg, dtype=np.int64), (k.height, k.width))
    hit = (zb < 1.0) & np.isin(seg, list(bodies))
    if not hit.any():
        return np.zeros((0, 3))
    v, u = np.nonzero(hit)
    z = linearize_depth(zb[v, u], NEAR, FAR)
    cam = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """The first point of each ``spacing`` grid cell, in input order (float64 ``(M, 3)``)."""
    if points.shape[0] == 0:
        return points
    cells = np.floor(points / spacing).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]  # one int64 per cell
    _, first = np.unique(keys, return_index=True)
    return points[np.sort(first)]


def sample_object_surface(sim: Simulator, index: int, spacing: float = SPACING, views: int = VIEWS) -> np.ndarray:
    """Surface points of ``sim.objects[index]`` (see the module docstring), float64 ``(M, 3)`` world.

    Args:
        sim: A built simulator.
        index: Position of the object in ``sim.objects``.
        spacing: Grid cell of the thinning, meters (> 0).
        views: Render directions (>= 1).
    """
    if not spacing > 0:
        raise ValueError(f"spacing: expected > 0, got {spacing}")
    obj = sim.objects[index]
    lo, hi = np.asarray(obj.aabb_min, dtype=np.float64), np.asarray(obj.aabb_max, dtype=np.float64)
    centre = (lo + hi) / 2.0
    radius = float(np.linalg.norm(hi - lo)) / 2.0 + float(obj.visual_margin) + 0.01
    half_fov = math.radians(FOV_DEG) / 2.0
    distance = max(radius / math.sin(half_fov) * 1.05, radius + 2.0 * NEAR)
    side = int(np.clip(math.ceil(2.0 * distance * math.tan(half_fov) / spacing), _MIN_SIDE, _MAX_SIDE))
    k = camera_intrinsics(side, side, FOV_DEG)
    chunks = []
    with _alone(sim, obj.bodies):
        for direction in sphere_directions(views):
            up = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
            pose = look_at(centre + direction * distance, centre, up)
            chunks.append(_render_points(sim, pose, k, set(obj.bodies)))
    return thin(np.concatenate(chunks) if chunks else np.zeros((0, 3)), spacing)


def sample_scene_surfaces(
    sim: Simulator, spacing: float = SPACING, views: int = VIEWS
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Surface points of every object of a scene with their class.

    Returns:
        ``(points, labels, class_names)``: float64 ``(N, 3)``, int64 ``(N,)`` indices into ``class_names`` (the
        scene's sorted class names).
    """
    class_names = sorted({o.cls for o in sim.objects})
    points, labels = [], []
    for i, obj in enumerate(sim.objects):
        pts = sample_object_surface(sim, i, spacing, views)
        points.append(pts)
        labels.append(np.full(pts.shape[0], class_names.index(obj.cls), dtype=np.int64))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), class_names
    return np.concatenate(points), np.concatenate(labels), class_names


def write_sim_gt3d(
    sim: Simulator, gt_dir: str | os.PathLike[str], spacing: float = SPACING, views: int = VIEWS
) -> tuple[Path, Path, Path]:
    """Sample the scene's object surfaces and write them into ``gt_dir`` in the custom form.

    Returns:
        The paths of ``vertices.ply``, ``labels.txt`` and ``classes.txt``.
    """
    points, labels, class_names = sample_scene_surfaces(sim, spacing, views)
    comment = f"o2vmap sim scene {sim.spec.name} seed {sim.seed}: object surface samples, {spacing} m grid"
    return write_labelled_points(gt_dir, points, labels, class_names, comment=comment)
