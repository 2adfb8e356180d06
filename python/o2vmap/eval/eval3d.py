"""The public 3D protocol end to end on one map: labelled points -> ground-truth vertices -> scores.

:func:`load_ground_truth` reads a scene's ground truth for a protocol (``replica``, ``scannet20``,
``scannet200`` or ``custom``); :func:`evaluate_map` labels the map's points (:mod:`~o2vmap.eval.labels3d`),
transfers them to the ground-truth vertices and scores the result (:mod:`~o2vmap.eval.protocol3d`);
:func:`write_pred_labels` writes the per-vertex prediction in the form the public protocol's scripts read (one
class index per line, -1 = none). ``o2vmap eval-3d`` (:mod:`o2vmap.commands.eval3d`) wraps them.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.eval.gt3d import GroundTruth3D
from o2vmap.eval.labels3d import DEFAULT_K, DEFAULT_TEMPLATE, LabelledPoints, labelled_points, transfer_labels
from o2vmap.eval.protocol3d import confusion_3d, scores_from_confusion

PROTOCOLS: tuple[str, ...] = ("replica", "scannet20", "scannet200", "custom")
"""Protocols :func:`load_ground_truth` reads."""


def load_ground_truth(
    protocol: str,
    gt: str | os.PathLike[str] | None = None,
    *,
    gt_vertices: str | os.PathLike[str] | None = None,
    gt_labels: str | os.PathLike[str] | None = None,
    classes: str | os.PathLike[str] | None = None,
    tsv: str | os.PathLike[str] | None = None,
) -> GroundTruth3D:
    """A scene's ground truth for a protocol.

    Args:
        protocol: One of :data:`PROTOCOLS`.
        gt: ``replica``: the scene folder, its ``habitat/`` or ``mesh_semantic.ply``; ``scannet*``: the scene
            folder or ``<scene>_vh_clean_2.labels.ply``; ``custom``: a folder with ``vertices.ply``,
            ``labels.txt``, ``classes.txt``.
        gt_vertices: A vertices PLY (custom; or, with ``gt_labels``, the mesh whose vertices a named protocol's
            per-vertex id file labels; default: ``gt`` when it is a PLY).
        gt_labels: custom: class index per vertex; named protocols: the dataset's class id per vertex (OVO's
            ``semantic_gt/<scene>.txt`` form), used instead of the mesh's own labels.
        classes: custom only: the class names file.
        tsv: scannet200 only: ``scannetv2-labels.combined.tsv`` (searched beside the mesh when None).

    Raises:
        ValueError: Unknown protocol or arguments that do not fit it (the message names the argument).
        FileNotFoundError: Missing files.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if protocol == "custom":
        from o2vmap.eval.gt3d_custom import custom_paths, read_custom_gt

        if tsv is not None:
            raise ValueError("--tsv: applies to --protocol scannet200 only")
        return read_custom_gt(*custom_paths(gt, gt_vertices, gt_labels, classes))
    if classes is not None:
        raise ValueError(f"--classes: applies to --protocol custom only (the {protocol} classes are built in)")
    if tsv is not None and protocol != "scannet200":
        raise ValueError("--tsv: applies to --protocol scannet200 only")
    if gt_labels is not None:
        vertices = gt_vertices
        if vertices is None and gt is not None and Path(gt).is_file():
            vertices = gt
        if vertices is None:
            raise ValueError("--gt-vertices: required with --gt-labels (the PLY whose vertices the labels follow)")
        if protocol == "replica":
            from o2vmap.eval.gt3d_replica import read_replica_vertex_labels

            return read_replica_vertex_labels(vertices, gt_labels)
        from o2vmap.eval.gt3d_scannet import read_scannet_vertex_labels

        return read_scannet_vertex_labels(vertices, gt_labels, protocol)
    if gt_vertices is not None:
        raise ValueError(f"--gt-vertices: with --protocol {protocol}, only together with --gt-labels")
    if gt is None:
        raise ValueError(f"--gt: required for --protocol {protocol}")
    if protocol == "replica":
        from o2vmap.eval.gt3d_replica import read_replica_gt

        return read_replica_gt(gt)
    from o2vmap.eval.gt3d_scannet import read_scannet_gt

    return read_scannet_gt(gt, protocol, tsv)


def score_prediction(gt: GroundTruth3D, pred: np.ndarray, ignore_background: bool = False) -> dict[str, Any]:
    """The protocol's scores of a per-vertex prediction.

    Args:
        gt: The ground truth.
        pred: int ``(V,)`` predicted class per vertex, -1 = none.
        ignore_background: Drop the protocol's background classes (walls, floor, ceiling ...) from the scores and
            their vertices from the ground truth (OVO's ``--ignore_background``).

    Returns:
        :func:`~o2vmap.eval.protocol3d.scores_from_confusion`'s dict plus ``confusion`` (list of C rows of
        C + 1 counts, the last column "no prediction"), ``ignored_classes`` and vertex counts.
    """
    protocol = gt.protocol
    target = gt.labels.copy()
    ignored = sorted(protocol.background) if ignore_background else []
    if ignored:
        target[np.isin(target, ignored)] = -1
    conf = confusion_3d(target, np.asarray(pred, dtype=np.int64), protocol.num_classes)
    out = scores_from_confusion(conf, protocol.class_names, ignored, protocol.splits)
    out["ignored_classes"] = [protocol.class_names[i] for i in ignored]
    out["gt_vertices"] = int(target.size)
    out["scored_vertices"] = int((target >= 0).sum())
    out["confusion"] = conf.tolist()
    return out


def evaluate_map(
    mapper: Any,
    gt: GroundTruth3D,
    *,
    template: str = DEFAULT_TEMPLATE,
    k: int = DEFAULT_K,
    source: str = "leaves",
    ignore_background: bool = False,
) -> tuple[dict[str, Any], np.ndarray]:
    """Score a map on a scene's ground truth with the public 3D protocol.

    Args:
        mapper: A :class:`o2vmap.mapper.Mapper` (e.g. ``load_run_for_queries(run_dir)[0]``).
        gt: The scene's ground truth (:func:`load_ground_truth`), in the map's world frame.
        template: Prompt template of the class names.
        k: Neighbours per ground-truth vertex.
        source: Labelled points: ``leaves`` (observed leaves sampled at the finest leaf side), ``centres`` (one per
            leaf) or ``surface`` (field mesh vertices); see :mod:`o2vmap.eval.labels3d`.
        ignore_background: See :func:`score_prediction`.

    Returns:
        ``(report, pred)``: the report dict (``miou``, ``macc``, ``fmiou``, ``fmacc``, ``per_class``, ``splits``,
        ``template``, ``point_source``, ``k`` and what was counted) and int64 ``(V,)`` predicted class per vertex.
    """
    start = time.perf_counter()
    protocol = gt.protocol
    points: LabelledPoints = labelled_points(mapper, list(protocol.class_names), template, source)
    pred, distance = transfer_labels(points.points, points.labels, gt.vertices, k)
    report: dict[str, Any] = {"protocol": protocol.name}
    report.update(score_prediction(gt, pred, ignore_background))
    scored = gt.labels >= 0
    labelled = int((points.labels >= 0).sum())
    report.update(
        {
            "template": template,
            "prompts": [template.format(n) for n in protocol.class_names],
            "point_source": source,
            "rule": "argmax of each observed leaf's relevancy over all of the protocol's classes (every class "
            "competes, so no 'none' is needed); unobserved leaves get no class; each vertex takes the majority "
            "class of its k nearest labelled points",
            "k": int(k),
            "tie_break": "smallest class index among the most frequent",
            "map_points": int(points.labels.size),
            "labelled_points": labelled,
            "predicted_classes": int(np.unique(points.labels[points.labels >= 0]).size),
            "nearest_point_m": {
                "median": float(np.median(distance[scored])) if scored.any() else None,
                "p90": float(np.percentile(distance[scored], 90)) if scored.any() else None,
            },
            "embedder": getattr(getattr(mapper, "embedder", None), "name", None),
            "simulated_features": bool(getattr(mapper, "simulated", False)),
            "classes": list(protocol.class_names),
            "protocol_info": protocol.to_json(),
            "gt_files": list(gt.files),
            "gt_notes": dict(gt.notes),
            "seconds": time.perf_counter() - start,
        }
    )
    return report, pred


def write_pred_labels(path: str | os.PathLike[str], pred: np.ndarray) -> Path:
    """Write one predicted class index per line, in ground-truth vertex order (-1 = none), atomically."""
    from o2vmap.io.atomic import atomic_write_text

    values = np.asarray(pred, dtype=np.int64).reshape(-1)
    return atomic_write_text(path, "".join(f"{v}\n" for v in values.tolist()))


def write_report_3d(path: str | os.PathLike[str], report: dict[str, Any]) -> Path:
    """Write the report as JSON atomically (NaN and infinities become null, numpy scalars plain numbers)."""
    from o2vmap.io.atomic import atomic_write_json

    return atomic_write_json(path, _json_safe(report))


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
