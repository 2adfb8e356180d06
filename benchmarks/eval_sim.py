"""Evaluation bars on the built-in simulated scenes (not part of the default test run).

For each scene: render it (cached under ``--cache``), then run ``full, 2d, no-voting, no-split`` with the
``oracle`` embedder (SIMULATED features from ground truth) and with ``conse``, both on the same MobileSAM masks
(segmented once per frame and shared by both runs). Prints one JSON object with every figure, the settings
and the bars of issue 6:

- oracle + mobilesam: full mean IoU >= 1.5 x 2d, full > no-voting, full > no-split;
- conse + mobilesam: full > 2d.

Run: ``PYTHONPATH=python python3 benchmarks/eval_sim.py --frames 30 --size 160x120``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.datasets.sim import make_scene
from o2vmap.datasets.sim_scenes import SCENES
from o2vmap.eval.cache import image_key
from o2vmap.eval.report import format_table
from o2vmap.eval.runner import EvalConfig, run_eval
from o2vmap.perception import MaskSet, Segmenter, make_embedder, make_segmenter


class MemoSegmenter(Segmenter):
    """Segments each distinct image once (keyed by its pixels) so both embedder runs share the masks."""

    def __init__(self, inner: Segmenter) -> None:
        """Wrap a segmenter."""
        self.inner = inner
        self.name = inner.name
        self.memo: dict[bytes, MaskSet] = {}

    def segment(self, rgb: np.ndarray, *args: object, **kwargs: object) -> MaskSet:
        """The wrapped segmenter's masks, computed once per image."""
        key = image_key(rgb)
        if key not in self.memo:
            self.memo[key] = self.inner.segment(rgb, *args, **kwargs)
        return self.memo[key]


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def _bars(oracle: dict[str, Any] | None, conse: dict[str, Any] | None) -> dict[str, Any]:
    def iou(report: dict[str, Any] | None, method: str) -> float | None:
        if report is None or method not in report["methods"]:
            return None
        return report["methods"][method]["mean_iou"]

    out: dict[str, Any] = {}
    full, two_d = iou(oracle, "full"), iou(oracle, "2d")
    if full is not None and two_d is not None:
        out["oracle_full_ge_1.5x_2d"] = bool(full >= 1.5 * two_d)
    for other in ("no-voting", "no-split"):
        value = iou(oracle, other)
        if full is not None and value is not None:
            out[f"oracle_full_gt_{other}"] = bool(full > value)
    full_c, two_d_c = iou(conse, "full"), iou(conse, "2d")
    if full_c is not None and two_d_c is not None:
        out["conse_full_gt_2d"] = bool(full_c > two_d_c)
    return out


def main() -> int:
    """Run the benchmark and print the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    parser.add_argument("--frames", type=int, default=30, help="frames per scene")
    parser.add_argument("--size", type=_size, default=(160, 120), help="image size WxH")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--embedders", default="oracle,conse", help="comma-separated embedders")
    parser.add_argument("--segmenter", default="mobilesam", help="segmenter name")
    parser.add_argument("--points-per-side", type=int, default=8, help="MobileSAM point grid side")
    parser.add_argument(
        "--semantic-every",
        type=int,
        default=2,
        help="perception every n-th mapped frame (default 2 = --eval-every: the map perceives the frames the 2d "
        "baseline is scored on)",
    )
    parser.add_argument("--eval-every", type=int, default=2, help="evaluate every n-th frame")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--cache", default="/tmp/o2vmap_eval_sim", help="folder of rendered scenes")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    width, height = args.size
    options = {"points_per_side": args.points_per_side} if args.segmenter in ("mobilesam", "sam") else {}
    segmenter = MemoSegmenter(make_segmenter(args.segmenter, **options))
    embedders = {name: make_embedder(name) for name in args.embedders.split(",") if name}
    start = time.perf_counter()
    results: dict[str, Any] = {}
    for scene in args.scenes.split(","):
        folder = Path(args.cache) / f"{scene}_s{args.seed}_{args.frames}f_{width}x{height}"
        if not (folder / "poses.txt").exists():
            make_scene(folder, scene, frames=args.frames, seed=args.seed, width=width, height=height, overwrite=True)
        segmenter.memo.clear()
        reports: dict[str, Any] = {}
        for name, embedder in embedders.items():
            config = EvalConfig(
                embedder=name,
                segmenter=args.segmenter,
                semantic_every=args.semantic_every,
                eval_every=args.eval_every,
            )
            report = run_eval(
                folder,
                config,
                segmenter=segmenter,
                embedder=embedder,
                progress=lambda line, s=scene, n=name: print(f"[{s} {n}] {line}", file=sys.stderr, flush=True),
            )
            print(format_table(report), file=sys.stderr)
            reports[name] = report
        results[scene] = {
            "figures": {
                name: {
                    m: {
                        "mean_iou": e["mean_iou"],
                        "miou3d": e["miou3d"],
                        "per_query": e["per_query"],
                        "seconds": e["seconds"],
                    }
                    for m, e in r["methods"].items()
                }
                for name, r in reports.items()
            },
            "bars": _bars(reports.get("oracle"), reports.get("conse")),
        }
    out = {
        "settings": {
            "frames": args.frames,
            "size": [width, height],
            "seed": args.seed,
            "segmenter": args.segmenter,
            "points_per_side": args.points_per_side,
            "semantic_every": args.semantic_every,
            "eval_every": args.eval_every,
            "preset": "cpu",
            "field": False,
            "note": "oracle = SIMULATED language features from ground truth; conse = real ImageNet-ConSE features",
        },
        "scenes": results,
        "seconds": time.perf_counter() - start,
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
