"""Replica semantic ground truth: ``habitat/mesh_semantic.ply`` + ``habitat/info_semantic.json`` -> 51 classes.

``mesh_semantic.ply`` stores an ``object_id`` per face (Replica's faces are quads; any polygon size is read);
``info_semantic.json`` gives each object's ``class_id`` (its ``objects`` list, else its ``id_to_label`` list).
A vertex takes the object of its faces; a vertex whose faces belong to different objects is ambiguous and left
unlabelled, as in OpenNeRF's Replica ground truth (the ground truth of OVO's table). The object's Replica class id
becomes one of the 51 evaluation classes through the protocol's id map (:mod:`o2vmap.eval.classes3d`); any other
id (object 0, unlisted objects, the 50 classes outside the protocol, -1, -2, 256) is ignored.

The vertices are those of the semantic mesh, in its own frame: that is the trajectory's world frame when the
frames were rendered from the same mesh. For ground truth already reduced to per-vertex class ids (OVO's
``semantic_gt/<scene>.txt`` over ``<scene>_mesh.ply``), pass the labels file with the vertices PLY instead
(:func:`read_replica_vertex_labels`).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.eval.classes3d import Protocol3D, load_protocol
from o2vmap.eval.gt3d import GroundTruth3D, labels_for_vertices, ply_vertices, read_int_lines, read_ply
from o2vmap.io.ply_read import PlyElement

_LOG = logging.getLogger(__name__)

MESH_FILE = "mesh_semantic.ply"
"""The semantic mesh's file name (in a scene's ``habitat/`` folder)."""
INFO_FILE = "info_semantic.json"
"""The object -> class table's file name (beside the mesh)."""


def replica_paths(gt: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(mesh_semantic.ply, info_semantic.json)`` from a scene folder, its ``habitat/`` folder or the mesh file.

    Raises:
        FileNotFoundError: Neither file layout is found (names ``--gt``).
    """
    p = Path(gt)
    if p.is_file():
        mesh = p
    elif (p / "habitat" / MESH_FILE).is_file():
        mesh = p / "habitat" / MESH_FILE
    elif (p / MESH_FILE).is_file():
        mesh = p / MESH_FILE
    else:
        raise FileNotFoundError(
            f"--gt: no Replica semantic mesh: expected {p}/habitat/{MESH_FILE}, {p}/{MESH_FILE} or the PLY itself"
        )
    info = mesh.parent / INFO_FILE
    if not info.is_file():
        raise FileNotFoundError(f"--gt: {info} not found (the object classes of {mesh})")
    return mesh, info


def object_classes(info: dict[str, Any], path: str | os.PathLike[str]) -> dict[int, int]:
    """Object id -> Replica class id, from ``info_semantic.json``'s ``objects`` (else ``id_to_label``).

    Raises:
        ValueError: Neither list is present or well-formed.
    """
    objects = info.get("objects")
    if isinstance(objects, list) and objects:
        out: dict[int, int] = {}
        for i, obj in enumerate(objects):
            if not isinstance(obj, dict) or "id" not in obj or "class_id" not in obj:
                raise ValueError(f"--gt: {path}: objects[{i}] needs 'id' and 'class_id'")
            try:
                out[int(obj["id"])] = int(obj["class_id"])
            except (TypeError, ValueError):
                raise ValueError(f"--gt: {path}: objects[{i}]: 'id' and 'class_id' must be integers") from None
        return out
    table = info.get("id_to_label")
    if isinstance(table, list) and table:
        try:
            return {i: int(c) for i, c in enumerate(table)}
        except (TypeError, ValueError):
            raise ValueError(f"--gt: {path}: id_to_label must be a list of integers") from None
    raise ValueError(f"--gt: {path}: expected an 'objects' list (id, class_id) or an 'id_to_label' list")


def _check_class_names(info: dict[str, Any], protocol: Protocol3D, path: Path) -> list[str]:
    """Warnings where the file names one of the protocol's class ids differently."""
    names = protocol.extra.get("raw_class_names", {})
    problems = []
    for entry in info.get("classes", []) if isinstance(info.get("classes"), list) else []:
        if not isinstance(entry, dict) or "id" not in entry or "name" not in entry:
            continue
        expected = names.get(str(entry["id"])) if isinstance(names, dict) else None
        if expected is not None and int(entry["id"]) in protocol.raw_ids and str(entry["name"]) != expected:
            problems.append(f"class id {entry['id']} is {entry['name']!r} in {path.name}, {expected!r} in the protocol")
    for line in problems:
        _LOG.warning("%s", line)
    return problems


def face_lists(face: PlyElement, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Flattened ``(vertex index, face number)`` pairs of a PLY face element's vertex lists (any polygon size)."""
    names = [q.name for q in face.properties if q.count_type is not None]
    key = next((n for n in ("vertex_indices", "vertex_index") if n in names), None)
    if key is None:
        raise ValueError(f"--gt: {path}: faces have no vertex_indices list (found {[q.name for q in face.properties]})")
    flat, rows = face.list_rows(key)
    return flat.astype(np.int64), rows


def vertex_objects(
    num_vertices: int, face_vertices: np.ndarray, face_of: np.ndarray, face_objects: np.ndarray
) -> np.ndarray:
    """Object id of each vertex from its faces; -1 where its faces disagree (ambiguous) or it has none.

    Args:
        num_vertices: V.
        face_vertices: int ``(P,)`` vertex index of each (face, corner) pair.
        face_of: int ``(P,)`` the pair's face.
        face_objects: int ``(F,)`` object id per face.
    """
    if face_vertices.size and (face_vertices.min() < 0 or face_vertices.max() >= num_vertices):
        raise ValueError("faces: vertex index out of range")
    obj = np.asarray(face_objects, dtype=np.int64)[face_of]
    lo = np.full(num_vertices, np.iinfo(np.int64).max)
    hi = np.full(num_vertices, np.iinfo(np.int64).min)
    np.minimum.at(lo, face_vertices, obj)
    np.maximum.at(hi, face_vertices, obj)
    return np.where((lo == hi), lo, -1)


def read_replica_gt(gt: str | os.PathLike[str]) -> GroundTruth3D:
    """Read a Replica scene's semantic mesh into the 51-class protocol (see the module docstring).

    Args:
        gt: The scene folder (with ``habitat/``), its ``habitat/`` folder or ``mesh_semantic.ply``.

    Raises:
        FileNotFoundError: Missing files.
        ValueError: Malformed files (the message names the file and what was expected).
    """
    protocol = load_protocol("replica")
    mesh_path, info_path = replica_paths(gt)
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"--gt: {info_path}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    if not isinstance(info, dict):
        raise ValueError(f"--gt: {info_path}: expected a JSON object")
    classes_of_object = object_classes(info, info_path)
    warnings = _check_class_names(info, protocol, info_path)
    data = read_ply(mesh_path, "--gt")
    vertices = ply_vertices(data)
    if "face" not in data:
        raise ValueError(f"--gt: {mesh_path}: no 'face' element (the semantic mesh stores object ids per face)")
    face = data["face"]
    if "object_id" not in [q.name for q in face.properties]:
        raise ValueError(f"--gt: {mesh_path}: faces have no 'object_id' property")
    flat, face_of = face_lists(face, mesh_path)
    objects = vertex_objects(vertices.shape[0], flat, face_of, np.asarray(face["object_id"], dtype=np.int64))
    known = np.array(sorted(classes_of_object), dtype=np.int64)
    raw = np.full(vertices.shape[0], -1, dtype=np.int64)
    if known.size:
        class_ids = np.array([classes_of_object[int(i)] for i in known], dtype=np.int64)
        pos = np.clip(np.searchsorted(known, objects), 0, known.size - 1)
        hit = (objects >= 0) & (known[pos] == objects)
        raw[hit] = class_ids[pos[hit]]
    labels = protocol.classes_of_raw(raw)
    notes = {
        "ambiguous_vertices": int(((objects < 0) & np.isin(np.arange(vertices.shape[0]), flat)).sum()),
        "class_name_mismatches": warnings,
    }
    return GroundTruth3D(vertices, labels, protocol, files=(str(mesh_path), str(info_path)), notes=notes)


def read_replica_vertex_labels(vertices: str | os.PathLike[str], labels: str | os.PathLike[str]) -> GroundTruth3D:
    """Per-vertex Replica class ids (one per line, OVO's ``semantic_gt/<scene>.txt``) over a vertices PLY.

    Raises:
        FileNotFoundError: Missing files.
        ValueError: Counts that do not match.
    """
    protocol = load_protocol("replica")
    verts = ply_vertices(read_ply(vertices, "--gt-vertices"))
    raw = read_int_lines(labels, "--gt-labels")
    labels_for_vertices(raw, verts, "--gt-labels", labels)
    return GroundTruth3D(verts, protocol.classes_of_raw(raw), protocol, files=(str(vertices), str(labels)))
