"""Binary glTF (``.glb``) meshes with vertex colors, written with trimesh (Blender, three.js, RViz 2, MeshLab open them).

glTF's scene convention is y-up; o2vmap writes the map's world coordinates as they are (the simulator's world is
z-up), so a viewer may show the scene lying on its side: rotate it there, the file keeps the map's metric frame.
Extra per-vertex values (e.g. a query's relevance) go into the primitive as glTF application-specific attributes,
named with a leading underscore (``_RELEVANCE``), which trimesh reads back into ``vertex_attributes``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from o2vmap.io.atomic import atomic_write_bytes

GLB_SUFFIXES = (".glb",)
"""Mesh file suffixes written as binary glTF."""


def write_glb(
    path: str | os.PathLike[str],
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    colors: npt.ArrayLike,
    attributes: dict[str, npt.ArrayLike] | None = None,
) -> Path:
    """Write a triangle mesh with per-vertex colors as ``.glb``, atomically.

    Args:
        path: Destination ``.glb``.
        vertices: ``(V, 3)`` positions (written as float32).
        faces: ``(F, 3)`` vertex indices.
        colors: ``(V, 3)`` or ``(V, 4)`` uint8 RGB(A) vertex colors (glTF ``COLOR_0``).
        attributes: Optional name -> ``(V,)`` float values, stored as ``_NAME`` vertex attributes.

    Returns:
        The destination path.

    Raises:
        ValueError: Shapes that do not match (names the array).
        RuntimeError: trimesh is not installed (names the extra that installs it).
    """
    try:
        import trimesh
        from trimesh.exchange.gltf import export_glb
    except ImportError:
        raise RuntimeError("--mesh .glb needs trimesh (pip install 'o2vmap[export]')") from None
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64)
    c = np.asarray(colors)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= v.shape[0])):
        raise ValueError(f"faces: expected (F, 3) indices below {v.shape[0]}, got shape {f.shape}")
    if c.shape not in ((v.shape[0], 3), (v.shape[0], 4)):
        raise ValueError(f"colors: expected shape ({v.shape[0]}, 3) or ({v.shape[0]}, 4), got {c.shape}")
    rgba = np.full((v.shape[0], 4), 255, np.uint8)
    rgba[:, : c.shape[1]] = np.clip(c, 0, 255).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=v, faces=f, vertex_colors=rgba, process=False)
    for name, values in (attributes or {}).items():
        a = np.asarray(values, np.float32)
        if a.shape != (v.shape[0],):
            raise ValueError(f"attributes[{name!r}]: expected shape ({v.shape[0]},), got {a.shape}")
        mesh.vertex_attributes["_" + name.upper().lstrip("_")] = a
    return atomic_write_bytes(path, export_glb(mesh, include_normals=False))
