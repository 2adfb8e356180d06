"""The field's mesh as a binary PLY file (x, y, z float; red, green, blue uchar; faces), written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from o2vmap.field.mesh import Mesh
from o2vmap.io.ply import write_ply as write_ply_table


def write_mesh_ply(path: str | os.PathLike[str], mesh: Mesh) -> Path:
    """Write a binary little-endian PLY (x, y, z float; red, green, blue uchar; faces) atomically.

    Args:
        path: Destination file; written to a temporary file in the same folder, then renamed.
        mesh: The mesh.

    Returns:
        The destination path.
    """
    path = Path(path)
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces)
    c = np.asarray(mesh.colors, np.uint8)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"mesh.vertices: expected shape (V, 3), got {v.shape}")
    if c.shape != v.shape:
        raise ValueError(f"mesh.colors: expected shape {v.shape}, got {c.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh.faces: expected shape (F, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError("mesh.faces: vertex index out of range")
    # the layout of o2vmap.io.ply.write_ply: float x y z, uchar red green blue, uchar-int face lists
    return write_ply_table(path, v, {"rgb": c}, faces=f, comment="o2vmap neural field mesh")


def read_mesh_ply(path: str | os.PathLike[str]) -> Mesh:
    """Read a PLY written by :func:`write_mesh_ply` (for tests and tools)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in header if h.startswith("element face")).split()[-1])
    vert = np.frombuffer(data, dtype=[("p", "<f4", 3), ("c", "u1", 3)], count=nv, offset=end)
    face = np.frombuffer(data, dtype=[("n", "u1"), ("i", "<i4", 3)], count=nf, offset=end + vert.nbytes)
    return Mesh(vert["p"].copy(), face["i"].astype(np.int32), vert["c"].copy())
