"""ScanNet ground truth: ``<scene>_vh_clean_2.labels.ply`` (+ ``scannetv2-labels.combined.tsv``) -> 20 or 200.

- ``scannet20``: the PLY's vertex property ``label`` is the NYU40 id of each vertex; the 20 benchmark ids become
  the protocol's classes, every other id (0 = unannotated, the 20 others) is ignored.
- ``scannet200``: NYU40 cannot be split into the 200 categories, so the ids come from the scene's annotation, as
  ScanNet200's ``preprocess_scannet200.py`` derives them: each segment group of
  ``<scene>_vh_clean.aggregation.json`` (its ``label`` is a raw category) covers the vertices whose
  ``<scene>_vh_clean_2.0.010000.segs.json`` segment is one of the group's; the raw category's ``id`` in the tsv
  (first row with that ``raw_category``) is the vertex's id when it is one of the 200, else 0; later groups
  overwrite earlier ones. These files sit beside the PLY in a ScanNet scan folder.

Per-vertex ids already extracted (OVO's ``semantic_gt/`` or ``scannet200_gt/<scene>.txt``, one id per line in
the PLY's vertex order) can be passed instead (:func:`read_scannet_vertex_labels`). The vertices are the mesh's,
in the frame of ScanNet's camera poses (not axis-aligned).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from o2vmap.eval.classes3d import load_protocol
from o2vmap.eval.gt3d import GroundTruth3D, labels_for_vertices, ply_vertices, read_int_lines, read_ply

LABELS_SUFFIX = "_vh_clean_2.labels.ply"
"""File name suffix of the labelled mesh."""
TSV_FILE = "scannetv2-labels.combined.tsv"
"""ScanNet's raw category table."""
SEGS_SUFFIX = "_vh_clean_2.0.010000.segs.json"
"""Over-segmentation of the mesh (segment per vertex)."""
AGGREGATION_SUFFIXES = ("_vh_clean.aggregation.json", ".aggregation.json")
"""Instance annotation (segment groups with a raw category each)."""


def scannet_ply(gt: str | os.PathLike[str]) -> Path:
    """The labelled PLY from a scene folder (``<folder name>_vh_clean_2.labels.ply`` or the only one) or the file.

    Raises:
        FileNotFoundError: None found (names ``--gt``).
    """
    p = Path(gt)
    if p.is_file():
        return p
    if p.is_dir():
        named = p / f"{p.name}{LABELS_SUFFIX}"
        if named.is_file():
            return named
        found = sorted(p.glob(f"*{LABELS_SUFFIX}"))
        if len(found) == 1:
            return found[0]
    raise FileNotFoundError(f"--gt: no ScanNet labelled mesh: expected {p}/<scene>{LABELS_SUFFIX} or the PLY itself")


def find_tsv(ply: Path, tsv: str | os.PathLike[str] | None) -> Path:
    """The tsv: the given one, else ``scannetv2-labels.combined.tsv`` in the PLY's folder or up to two above.

    Raises:
        FileNotFoundError: Not found (names ``--tsv``).
    """
    if tsv is not None:
        path = Path(tsv)
        if not path.is_file():
            raise FileNotFoundError(f"--tsv: file not found: {path}")
        return path
    for folder in (ply.parent, ply.parent.parent, ply.parent.parent.parent):
        if (folder / TSV_FILE).is_file():
            return folder / TSV_FILE
    raise FileNotFoundError(f"--tsv: {TSV_FILE} not found beside {ply} or in the two folders above; pass --tsv PATH")


def read_tsv_ids(path: Path) -> dict[str, int]:
    """Raw category -> ``id`` (the first row of each category), from ``scannetv2-labels.combined.tsv``.

    Raises:
        ValueError: No ``raw_category`` / ``id`` columns, or an id that is not an integer.
    """
    with path.open(encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        if reader.fieldnames is None or not {"raw_category", "id"} <= set(reader.fieldnames):
            raise ValueError(f"--tsv: {path}: expected tab-separated columns 'id' and 'raw_category'")
        out: dict[str, int] = {}
        for line, row in enumerate(reader, start=2):
            name = row["raw_category"]
            if name in out:
                continue
            try:
                out[name] = int(row["id"])
            except (TypeError, ValueError):
                raise ValueError(f"--tsv: {path}:{line}: id {row['id']!r} is not an integer") from None
    return out


def _read_json(path: Path, what: str) -> object:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what}: {path}:{exc.lineno}: invalid JSON: {exc.msg}") from None


def scannet200_ids(ply: Path, num_vertices: int, tsv: Path, valid: set[int]) -> tuple[np.ndarray, list[str]]:
    """ScanNet category id per vertex from the scene's aggregation and segments (see the module docstring).

    Returns:
        ``(ids, files)``: int64 ``(V,)`` (0 = none) and the files read.

    Raises:
        FileNotFoundError: The segments or aggregation file is missing (names ``--gt``).
        ValueError: Malformed files.
    """
    scene = ply.name[: -len(LABELS_SUFFIX)] if ply.name.endswith(LABELS_SUFFIX) else ply.stem.split("_vh_clean")[0]
    segs_path = ply.parent / f"{scene}{SEGS_SUFFIX}"
    agg_path = next(
        (ply.parent / f"{scene}{s}" for s in AGGREGATION_SUFFIXES if (ply.parent / f"{scene}{s}").is_file()), None
    )
    if not segs_path.is_file() or agg_path is None:
        raise FileNotFoundError(
            f"--gt: scannet200 needs {scene}{SEGS_SUFFIX} and {scene}{AGGREGATION_SUFFIXES[0]} beside {ply} (the PLY's "
            "'label' holds NYU40 ids, which do not split into the 200 classes); or pass per-vertex ids with --gt-labels"
        )
    segs = _read_json(segs_path, "--gt")
    if not isinstance(segs, dict) or not isinstance(segs.get("segIndices"), list):
        raise ValueError(f"--gt: {segs_path}: expected an object with a 'segIndices' list")
    seg_of_vertex = np.asarray(segs["segIndices"], dtype=np.int64)
    if seg_of_vertex.shape != (num_vertices,):
        raise ValueError(f"--gt: {segs_path}: {seg_of_vertex.size} segment indices for {num_vertices} vertices")
    agg = _read_json(agg_path, "--gt")
    groups = agg.get("segGroups") if isinstance(agg, dict) else None
    if not isinstance(groups, list):
        raise ValueError(f"--gt: {agg_path}: expected an object with a 'segGroups' list")
    ids_of = read_tsv_ids(tsv)
    seg_ids = np.unique(seg_of_vertex)
    seg_label = np.zeros(seg_ids.size, dtype=np.int64)
    for i, group in enumerate(groups):  # per annotated object, not per vertex
        if not isinstance(group, dict) or "segments" not in group or "label" not in group:
            raise ValueError(f"--gt: {agg_path}: segGroups[{i}] needs 'segments' and 'label'")
        label_id = ids_of.get(str(group["label"]), 0)
        if label_id not in valid:
            label_id = 0
        members = np.asarray(group["segments"], dtype=np.int64)
        pos = np.clip(np.searchsorted(seg_ids, members), 0, max(seg_ids.size - 1, 0))
        hit = seg_ids[pos] == members if seg_ids.size else np.zeros(0, bool)
        seg_label[pos[hit]] = label_id
    ids = seg_label[np.searchsorted(seg_ids, seg_of_vertex)]
    return ids, [str(segs_path), str(agg_path), str(tsv)]


def read_scannet_gt(
    gt: str | os.PathLike[str], protocol_name: str, tsv: str | os.PathLike[str] | None = None
) -> GroundTruth3D:
    """Read a ScanNet scene's labelled mesh into ``scannet20`` or ``scannet200`` (see the module docstring).

    Args:
        gt: The scene folder or its ``<scene>_vh_clean_2.labels.ply``.
        protocol_name: ``scannet20`` or ``scannet200``.
        tsv: ``scannetv2-labels.combined.tsv`` (scannet200; searched beside the PLY when None).

    Raises:
        FileNotFoundError: Missing files.
        ValueError: Malformed files or an unknown protocol.
    """
    if protocol_name not in ("scannet20", "scannet200"):
        raise ValueError(f"protocol: expected scannet20 or scannet200, got {protocol_name!r}")
    protocol = load_protocol(protocol_name)
    ply = scannet_ply(gt)
    data = read_ply(ply, "--gt")
    vertices = ply_vertices(data)
    files = [str(ply)]
    if protocol_name == "scannet20":
        if "label" not in [q.name for q in data["vertex"].properties]:
            raise ValueError(f"--gt: {ply}: vertices have no 'label' property (NYU40 id per vertex)")
        raw = np.asarray(data["vertex"]["label"], dtype=np.int64).reshape(-1)
    else:
        valid = {int(r) for r in protocol.raw_ids if r is not None}
        raw, more = scannet200_ids(ply, vertices.shape[0], find_tsv(ply, tsv), valid)
        files += more
    return GroundTruth3D(vertices, protocol.classes_of_raw(raw), protocol, files=tuple(files))


def read_scannet_vertex_labels(
    vertices: str | os.PathLike[str], labels: str | os.PathLike[str], protocol_name: str
) -> GroundTruth3D:
    """Per-vertex ScanNet ids (NYU40 for ``scannet20``, category ids for ``scannet200``) over a vertices PLY.

    Raises:
        FileNotFoundError: Missing files.
        ValueError: Counts that do not match, or an unknown protocol.
    """
    if protocol_name not in ("scannet20", "scannet200"):
        raise ValueError(f"protocol: expected scannet20 or scannet200, got {protocol_name!r}")
    protocol = load_protocol(protocol_name)
    verts = ply_vertices(read_ply(vertices, "--gt-vertices"))
    raw = read_int_lines(labels, "--gt-labels")
    labels_for_vertices(raw, verts, "--gt-labels", labels)
    return GroundTruth3D(verts, protocol.classes_of_raw(raw), protocol, files=(str(vertices), str(labels)))
