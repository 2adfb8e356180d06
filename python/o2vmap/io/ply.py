"""Binary little-endian PLY with arbitrary per-vertex properties (Open3D / MeshLab / CloudCompare read them)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from o2vmap.io.atomic import atomic_write_bytes

_PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "i4": "int", "u4": "uint", "i2": "short"}


def write_ply(
    path: str | os.PathLike[str],
    vertices: npt.ArrayLike,
    properties: dict[str, npt.ArrayLike] | None = None,
    faces: npt.ArrayLike | None = None,
    comment: str | Sequence[str] = "o2vmap",
) -> Path:
    """Write points or a triangle mesh with extra vertex properties, atomically.

    Args:
        path: Destination ``.ply``.
        vertices: ``(V, 3)`` positions (written as float x, y, z).
        properties: Name -> ``(V,)`` array (``float32``, ``uint8``, ``int32``, ...); ``rgb`` as ``(V, 3)`` uint8
            is written as red, green, blue.
        faces: Optional ``(F, 3)`` vertex indices.
        comment: A header comment, or several (one ``comment`` line each; none may contain a line break).

    Returns:
        The destination path.

    Raises:
        ValueError: Shapes that do not match (the message names the array).
    """
    v = np.asarray(vertices, np.float32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
    columns: list[tuple[str, np.ndarray]] = [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2])]
    for name, values in (properties or {}).items():
        a = np.asarray(values)
        if name == "rgb":
            a = np.asarray(a, np.uint8)
            if a.shape != (v.shape[0], 3):
                raise ValueError(f"properties['rgb']: expected shape ({v.shape[0]}, 3), got {a.shape}")
            columns += [("red", a[:, 0]), ("green", a[:, 1]), ("blue", a[:, 2])]
            continue
        if a.shape != (v.shape[0],):
            raise ValueError(f"properties[{name!r}]: expected shape ({v.shape[0]},), got {a.shape}")
        if a.dtype == np.int64:
            a = a.astype(np.int32)
        elif a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if a.dtype.str.lstrip("<>|=") not in _PLY_TYPES:
            a = a.astype(np.float32)
        columns.append((name, a))
    dtype = np.dtype([(n, "<" + a.dtype.str.lstrip("<>|=")) for n, a in columns])
    table = np.empty(v.shape[0], dtype=dtype)
    for name, a in columns:
        table[name] = a
    comments = [comment] if isinstance(comment, str) else list(comment)
    if any("\n" in c or "\r" in c for c in comments):
        raise ValueError("comment: a PLY header comment cannot contain a line break")
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments)]
    header.append(f"element vertex {v.shape[0]}")
    header += [f"property {_PLY_TYPES[a.dtype.str.lstrip('<>|=')]} {n}" for n, a in columns]
    body = [table.tobytes()]
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces: expected shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise ValueError("faces: vertex index out of range")
        face = np.empty(f.shape[0], dtype=[("n", "u1"), ("i", "<i4", 3)])
        face["n"] = 3
        face["i"] = f
        header += [f"element face {f.shape[0]}", "property list uchar int vertex_indices"]
        body.append(face.tobytes())
    header.append("end_header")
    return atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + b"".join(body))


def read_ply_header(path: str | os.PathLike[str]) -> tuple[list[str], int]:
    """The header lines of a PLY file and the byte offset of its body (for tests and tools)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    return data[:end].decode("ascii").splitlines() + ["end_header"], end + len(b"end_header\n")


def colormap(values: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """``(N,)`` values in [0, 1] -> ``(N, 3)`` RGB uint8 (OpenCV's JET, the relevance colormap of the demo)."""
    import cv2

    v = np.clip(np.nan_to_num(np.asarray(values, np.float32).ravel()), 0.0, 1.0)
    bgr = cv2.applyColorMap((v * 255.0).round().astype(np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0, :]
    return np.ascontiguousarray(bgr[:, ::-1])
