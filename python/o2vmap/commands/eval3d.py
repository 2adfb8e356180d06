"""``o2vmap eval-3d RUN_DIR --protocol P --gt PATH --out REPORT.json [--pred-labels PRED.txt]``.

Scores a saved run with the public 3D semantic protocol (OVO's, :mod:`o2vmap.eval.eval3d`): each labelled point
of the map gets the argmax class of the protocol's prompts, each ground-truth vertex the majority class of its k
nearest labelled points; mIoU, mAcc, f-mIoU, f-mAcc (and Replica's head / common / tail) over the vertices.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from o2vmap.io.run_access import load_run_for_queries


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap eval-3d``."""
    from o2vmap.eval.eval3d import PROTOCOLS
    from o2vmap.eval.labels3d import DEFAULT_K, DEFAULT_TEMPLATE, POINT_SOURCES

    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("--protocol", required=True, choices=PROTOCOLS, help="class list and ground-truth reader")
    parser.add_argument(
        "--gt",
        type=Path,
        default=None,
        metavar="PATH",
        help="ground truth: replica: scene folder (habitat/mesh_semantic.ply + info_semantic.json); scannet20/200: "
        "scene folder or <scene>_vh_clean_2.labels.ply; custom: folder with vertices.ply, labels.txt, classes.txt "
        "(e.g. a sim scene's gt/)",
    )
    parser.add_argument(
        "--gt-vertices", type=Path, default=None, metavar="V.ply", help="vertices PLY (see --gt-labels)"
    )
    parser.add_argument(
        "--gt-labels",
        type=Path,
        default=None,
        metavar="L.txt",
        help="one label per vertex line: custom: class index (-1 = unlabelled); replica/scannet: the dataset's class "
        "id (OVO's semantic_gt/<scene>.txt form), over --gt-vertices",
    )
    parser.add_argument("--classes", type=Path, default=None, metavar="C.txt", help="custom: line i = class i's name")
    parser.add_argument("--tsv", type=Path, default=None, help="scannet200: scannetv2-labels.combined.tsv")
    parser.add_argument("--out", type=Path, required=True, metavar="REPORT.json", help="write the report here")
    parser.add_argument(
        "--pred-labels", type=Path, default=None, metavar="PRED.txt", help="write the class per ground-truth vertex"
    )
    parser.add_argument("--template", default=DEFAULT_TEMPLATE, help=f"prompt template (default {DEFAULT_TEMPLATE!r})")
    parser.add_argument("--k", type=int, default=DEFAULT_K, help=f"neighbours per vertex (default {DEFAULT_K})")
    parser.add_argument(
        "--points",
        default="leaves",
        choices=POINT_SOURCES,
        help="labelled points: observed leaf voxels sampled at the finest leaf side (default), one point per leaf "
        "centre, or the field's mesh vertices (runs with a field)",
    )
    parser.add_argument(
        "--ignore-background", action="store_true", help="leave the protocol's wall/floor/ceiling classes out"
    )


def run(args: argparse.Namespace) -> int:
    """Evaluate the run, write the report (and the prediction); returns the exit code."""
    from o2vmap.eval.eval3d import evaluate_map, load_ground_truth, write_pred_labels, write_report_3d
    from o2vmap.eval.labels3d import check_template

    if args.k < 1:
        raise ValueError(f"--k: expected >= 1, got {args.k}")
    try:
        check_template(args.template)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None
    gt = load_ground_truth(
        args.protocol,
        args.gt,
        gt_vertices=args.gt_vertices,
        gt_labels=args.gt_labels,
        classes=args.classes,
        tsv=args.tsv,
    )
    mapper, info = load_run_for_queries(args.run_dir)
    report, pred = evaluate_map(
        mapper, gt, template=args.template, k=args.k, source=args.points, ignore_background=args.ignore_background
    )
    report["run_dir"] = str(info.path)
    if args.pred_labels is not None:
        report["pred_labels"] = str(write_pred_labels(args.pred_labels, pred))
    write_report_3d(args.out, report)
    simulated = " (SIMULATED features)" if report["simulated_features"] else ""
    print(
        f"{args.protocol}: mIoU {_pct(report['miou'])}, mAcc {_pct(report['macc'])}, f-mIoU {_pct(report['fmiou'])}, "
        f"f-mAcc {_pct(report['fmacc'])} over {report['scored_classes']} classes, {report['scored_vertices']} vertices; "
        f"embedder {report['embedder']}{simulated}, points {report['point_source']}, k {report['k']}",
    )
    for name, split in report["splits"].items():
        print(f"  {name}: mIoU {_pct(split['miou'])}, mAcc {_pct(split['macc'])}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}"
