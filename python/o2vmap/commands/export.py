"""``o2vmap export RUN_DIR (--mesh OUT.ply | --points OUT.ply) [--query TEXT] [--instances OUT.json]``.

- ``--mesh``: the neural field's marching-cubes mesh with vertex colors; with ``--query`` the colors come from
  the relevance of each vertex's leaf voxel (JET colormap) and a float ``relevance`` property is added.
- ``--points``: one point per leaf voxel center with ``instance`` (int, -1 = none: the instance whose box holds the
  center and whose feature is closest to the leaf's), ``observed`` (uchar), ``label`` (int, -1 = unobserved: the
  argmax over the label list of the leaf's relevance to each label, as the 3D evaluation predicts labels) with
  ``label_relevance`` (float, the winning relevance), the label list as ``comment label <i> <name>`` header lines
  and, with ``--query``, ``relevance`` (float) and its colormap as colors. The label list is ``--labels`` or, by
  default, the run's class list (simulated scenes record one); without either, no label properties are written.
- ``--instances``: the instance list (id, centroid, extent, points, frames; with ``--query`` a ``score`` and
  ``relevancy`` each, best first).

All files are binary little-endian PLY / JSON written atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.io.run_access import load_run_for_queries
from o2vmap.viz.scene_data import relevance_at

INSTANCE_CHUNK_ELEMENTS = 1 << 22
"""Leaf x instance pairs tested at once by :func:`leaf_instances` (bounds its memory: ~40 MB of temporaries)."""
TIE_TOLERANCE = 1e-5
"""Cosines this close to a leaf's best count as tied; the first instance (table order) of a tie wins."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap export``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("--mesh", type=Path, default=None, metavar="OUT.ply", help="write the field's mesh")
    parser.add_argument("--points", type=Path, default=None, metavar="OUT.ply", help="write leaf voxel centers")
    parser.add_argument("--query", default=None, metavar="TEXT", help="color / score everything by this text")
    parser.add_argument("--instances", type=Path, default=None, metavar="OUT.json", help="write the instance list")
    parser.add_argument(
        "--labels",
        default=None,
        metavar="A,B,... | FILE",
        help="label list for the points' top-label property: comma-separated names or a text file with one name a "
        "line (default: the run's class list, if it records one)",
    )


def parse_labels(text: str | None, run_classes: dict[str, str] | None) -> list[str]:
    """The label list: ``--labels`` (names or a file of names) or the run's class names (sorted by id).

    Raises:
        ValueError: ``--labels`` names no label, or repeats one (the message names ``--labels``).
    """
    if text is None:
        classes = run_classes or {}
        names = [classes[k] for k in sorted(classes, key=int)]
        return list(dict.fromkeys(n for n in names if n))
    path = Path(text)
    if path.is_file():
        names = [line.strip() for line in path.read_text().splitlines()]
    else:
        names = [part.strip() for part in text.split(",")]
    names = [n for n in names if n]
    if not names:
        raise ValueError(f"--labels: expected comma-separated names or a file of names, got {text!r}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"--labels: repeated label(s) {repeated}")
    return names


def leaf_labels(
    mapper: Any, leaf_ids: np.ndarray, labels: list[str], seen: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Top label of each leaf: ``(label index (L,) int32, -1 = unobserved; its relevance (L,) float32)``.

    Each label is scored with :data:`o2vmap.eval.metrics3d.PROMPT_TEMPLATE` by the mapper's voxel relevance; the
    label is the argmax (:func:`o2vmap.eval.metrics3d.predict_labels`), as in the 3D evaluation. Leaves not
    ``seen`` (never observed) get label -1 and relevance 0.
    """
    from o2vmap.eval.metrics3d import PROMPT_TEMPLATE, predict_labels

    table = np.zeros((len(labels), leaf_ids.shape[0]), np.float32)
    for c, name in enumerate(labels):  # per label, not per voxel
        ids, rel, _ = mapper.voxel_relevance(PROMPT_TEMPLATE.format(name))
        table[c] = relevance_at(ids, rel, leaf_ids)
    best = predict_labels(table).astype(np.int32) if labels else np.zeros(leaf_ids.shape[0], np.int32)
    score = table[best, np.arange(leaf_ids.shape[0])] if labels else np.zeros(leaf_ids.shape[0], np.float32)
    return np.where(seen, best, -1).astype(np.int32), np.where(seen, score, 0.0).astype(np.float32)


def leaf_instances(
    mapper: Any,
    leaf_ids: np.ndarray,
    centers: np.ndarray,
    chunk_elements: int = INSTANCE_CHUNK_ELEMENTS,
    fused: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Instance id of each leaf (-1: none): among instances whose box holds the center, the closest feature.

    Vectorised over chunks of leaves, ``chunk_elements`` leaf x instance pairs at a time, so memory stays bounded
    (200k leaves x 500 instances would otherwise be 0.5 GB of dense temporaries). Instances with equal features
    (e.g. two tables) tie; the first of a tie (within :data:`TIE_TOLERANCE`) wins, so the answer does not depend on
    the chunking (matrix products of other shapes round differently in the last bits). ``fused``: the map's
    ``fused_features()`` when the caller already has them (they are read once otherwise).
    """
    table = mapper.map.instances()
    out = np.full(leaf_ids.shape[0], -1, np.int32)
    if len(table["ids"]) == 0 or leaf_ids.size == 0:
        return out
    ids, feats, _ = mapper.map.fused_features() if fused is None else fused
    leaf_feat = _rows(np.asarray(ids, np.int64), leaf_ids, feats).sum(axis=1)
    leaf_feat /= np.maximum(np.linalg.norm(leaf_feat, axis=1, keepdims=True), 1e-12)
    half = 0.5 * float(mapper.map.voxel_size)
    lo = np.asarray(table["extent_min"], np.float32) - half
    hi = np.asarray(table["extent_max"], np.float32) + half
    inst_feat = np.asarray(table["features"], np.float32).T  # (D, I)
    inst_ids = np.asarray(table["ids"])
    step = max(1, int(chunk_elements) // len(inst_ids))
    for start in range(0, leaf_ids.shape[0], step):
        c = np.asarray(centers[start : start + step], np.float32)
        inside = np.all((c[:, None, :] >= lo[None]) & (c[:, None, :] <= hi[None]), axis=2)  # (chunk, I)
        cos = np.where(inside, leaf_feat[start : start + step] @ inst_feat, -np.inf)
        best = np.argmax(cos >= cos.max(axis=1, keepdims=True) - TIE_TOLERANCE, axis=1)  # first of a tie
        hit = inside[np.arange(len(best)), best]
        out[start : start + step][hit] = inst_ids[best[hit]]
    return out


def run(args: argparse.Namespace) -> int:
    """Write the requested exports; returns the exit code."""
    from o2vmap.io.atomic import atomic_write_json
    from o2vmap.io.ply import colormap, write_ply

    if args.mesh is None and args.points is None and args.instances is None:
        raise ValueError("export: pass at least one of --mesh, --points, --instances")
    for name in ("mesh", "points"):
        path = getattr(args, name)
        if path is not None and path.suffix.lower() != ".ply":
            raise ValueError(f"--{name}: expected a .ply file, got {path}")
    mapper, info = load_run_for_queries(args.run_dir)
    labels = parse_labels(args.labels, info.run.get("classes"))
    relevance = None
    if args.query is not None:
        leaf_ids, rel, centers = mapper.voxel_relevance(args.query)
        relevance = (leaf_ids, rel)
    if args.mesh is not None:
        mesh = mapper.mesh()
        props: dict[str, Any] = {"rgb": mesh.colors}
        if relevance is not None:
            leaf = mapper.map.leaf_of_points(np.ascontiguousarray(mesh.vertices, np.float32))
            vertex_rel = relevance_at(*relevance, leaf)
            props = {"rgb": colormap(vertex_rel), "relevance": vertex_rel}
        write_ply(args.mesh, mesh.vertices, props, faces=mesh.faces, comment="o2vmap field mesh")
        print(f"wrote {args.mesh} ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    if args.points is not None:
        leaf_ids = np.asarray(mapper.map.leaf_ids(), np.int64)
        centers = mapper.map.nodes()[0][leaf_ids] if leaf_ids.size else np.zeros((0, 3), np.float32)
        fused = mapper.map.fused_features()  # (L, S, D): read once, used for instances and the observed mask
        seen = _rows(np.asarray(fused[0], np.int64), leaf_ids, fused[2].any(axis=1))
        props = {"instance": leaf_instances(mapper, leaf_ids, centers, fused=fused), "observed": seen}
        comments = ["o2vmap leaf voxel centers"]
        if labels:
            label, label_rel = leaf_labels(mapper, leaf_ids, labels, seen)
            props |= {"label": label, "label_relevance": label_rel}
            comments += [f"label {i} {name}" for i, name in enumerate(labels)]
        if relevance is not None:
            point_rel = relevance_at(*relevance, leaf_ids)
            props |= {"rgb": colormap(point_rel), "relevance": point_rel}
        write_ply(args.points, centers, props, comment=comments)
        print(f"wrote {args.points} ({len(leaf_ids)} points{f', {len(labels)} labels' if labels else ''})")
    if args.instances is not None:
        items = mapper.instances()
        if args.query is not None:
            hits = {h.id: h for h in mapper.query(args.query, top_k=max(1, len(items)))}
            for item in items:
                hit = hits.get(item["id"])
                item["score"] = None if hit is None else float(hit.score)
                item["relevancy"] = None if hit is None else float(hit.relevancy)
            items.sort(key=lambda it: -np.inf if it["score"] is None else -it["score"])
        atomic_write_json(args.instances, {"query": args.query, "instances": items})
        print(f"wrote {args.instances} ({len(items)} instances)")
    return 0


def _rows(ids: np.ndarray, wanted: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (one per id of ``ids``) for the ids ``wanted``; raises KeyError for an unknown id."""
    order = np.argsort(ids, kind="stable")
    pos = np.searchsorted(ids[order], wanted)
    pos = np.clip(pos, 0, max(0, ids.size - 1))
    if wanted.size and (ids.size == 0 or np.any(ids[order][pos] != wanted)):
        raise KeyError("leaf ids without fused features (map inconsistent)")
    return values[order[pos]]
