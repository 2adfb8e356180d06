"""Fusion under per-frame recognition mistakes: full, 2d, no-voting, no-split over oracle label noise P.

For each built-in scene (rendered once, cached under ``--cache``) and each ``P`` of ``--label-noise``, runs the
evaluation that ``o2vmap eval SCENE --embedder oracle --segmenter S --label-noise P --semantic-every 2
--eval-every 2`` runs (same :class:`~o2vmap.eval.runner.EvalConfig`, default decision rule), with the segmenter's
masks computed once per scene and shared by every ``P`` (the oracle draws its mistakes afresh for each ``P``, from
the same seed). Prints a markdown table and one JSON object with every figure, the settings, the command and the
issue-16 bar checks:

- ``full >= 1.5 x 2d`` and ``full > no-voting`` at ``P = 0.4`` (with ``--segmenter mobilesam``).

Run: ``PYTHONPATH=python python3 benchmarks/eval_noise.py --segmenter mobilesam --label-noise 0,0.2,0.4,0.6``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.datasets.sim import make_scene
from o2vmap.datasets.sim_scenes import SCENES
from o2vmap.eval.cache import image_key
from o2vmap.eval.runner import METHODS, EvalConfig, backend_options, mapper_config, run_eval
from o2vmap.perception import MaskSet, Segmenter, make_segmenter


class DiskMemoSegmenter(Segmenter):
    """Segments each distinct image once, keeping the masks in a folder (keyed by the pixels) across runs."""

    def __init__(self, inner: Segmenter, folder: Path) -> None:
        """Wrap a segmenter; masks go to ``folder/<image hash>.npz``."""
        self.inner = inner
        self.name = inner.name
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def segment(self, rgb: np.ndarray, *args: object, **kwargs: object) -> MaskSet:
        """The wrapped segmenter's masks, computed once per image."""
        path = self.folder / f"{image_key(rgb).hex()}.npz"
        if path.is_file():
            data = np.load(path)
            masks = np.unpackbits(data["bits"], axis=-1, count=rgb.shape[1]).astype(bool)
            return MaskSet.from_masks(masks.reshape(-1, *rgb.shape[:2]), data["scores"])
        out = self.inner.segment(rgb, *args, **kwargs)
        np.savez(path.with_suffix(".tmp.npz"), bits=np.packbits(out.masks, axis=-1), scores=out.scores)
        path.with_suffix(".tmp.npz").replace(path)
        return out


def _floats(text: str) -> list[float]:
    values = [float(v) for v in text.split(",") if v.strip()]
    if not values or any(not 0.0 <= v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"--label-noise: expected probabilities in [0, 1], got {text!r}")
    return values


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def _bars(figures: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The bar checks at P = 0.4 (when measured): full >= 1.5 x 2d and full > no-voting."""
    at = figures.get("0.4")
    if at is None:
        return {}
    full, two_d, voting = (at.get(m, {}).get("mean_iou") for m in ("full", "2d", "no-voting"))
    out: dict[str, Any] = {}
    if full is not None and two_d:
        out["full_over_2d"] = full / two_d
        out["full_ge_1.5x_2d"] = bool(full >= 1.5 * two_d)
    if full is not None and voting is not None:
        out["full_gt_no_voting"] = bool(full > voting)
    return out


def _table(results: dict[str, Any], noise: list[float]) -> str:
    """Markdown: one row per (scene, P), mean IoU of each method and full / 2d."""
    lines = ["| scene | P | " + " | ".join(METHODS) + " | full / 2d |", "|---|---|" + "---|" * (len(METHODS) + 1)]
    for scene, entry in results.items():
        for p in noise:
            row = entry["figures"][f"{p:g}"]
            cells = [f"{row[m]['mean_iou']:.3f}" if row[m]["mean_iou"] is not None else "-" for m in METHODS]
            full, two_d = row["full"]["mean_iou"], row["2d"]["mean_iou"]
            ratio = f"{full / two_d:.2f}" if full is not None and two_d else "-"
            lines.append(f"| {scene} | {p:g} | " + " | ".join(cells) + f" | {ratio} |")
    return "\n".join(lines)


def main() -> int:
    """Run the benchmark and print the table and the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    parser.add_argument("--frames", type=int, default=20, help="frames per scene")
    parser.add_argument("--size", type=_size, default=(160, 120), help="image size WxH")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--segmenter", default="mobilesam", help="segmenter name (mobilesam: the cpu preset's 8x8)")
    parser.add_argument("--label-noise", type=_floats, default=[0.0, 0.2, 0.4, 0.6], help="comma-separated P")
    parser.add_argument("--feature-noise", type=float, default=0.0, help="oracle feature noise S")
    parser.add_argument("--semantic-every", type=int, default=2, help="perception every n-th frame (default 2)")
    parser.add_argument("--eval-every", type=int, default=2, help="evaluate every n-th frame (default 2)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE, as o2vmap eval")
    parser.add_argument("--rule", default="classes", help="pixel decision rule (default classes, as o2vmap eval)")
    parser.add_argument("--no-3d", action="store_true", help="skip the voxel metrics")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--cache", default="/tmp/o2vmap_eval_sim", help="folder of rendered scenes")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    width, height = args.size
    start = time.perf_counter()
    results: dict[str, Any] = {}
    for scene in args.scenes.split(","):
        folder = Path(args.cache) / f"{scene}_s{args.seed}_{args.frames}f_{width}x{height}"
        if not (folder / "poses.txt").exists():
            make_scene(folder, scene, frames=args.frames, seed=args.seed, width=width, height=height, overwrite=True)
        segmenter = None
        figures: dict[str, Any] = {}
        noise_records: dict[str, Any] = {}
        for p in args.label_noise:
            config = EvalConfig(
                embedder="oracle",
                segmenter=args.segmenter,
                semantic_every=args.semantic_every,
                eval_every=args.eval_every,
                overrides=tuple(args.overrides),
                label_noise=p,
                feature_noise=args.feature_noise,
                with_3d=not args.no_3d,
                rule=args.rule,
            )
            if segmenter is None:  # one segmenter per scene, its masks shared by every P
                options = backend_options(mapper_config(config).perception, "segmenter", args.segmenter)
                digest = hashlib.blake2b(repr(sorted(options.items())).encode(), digest_size=8).hexdigest()
                key = f"{args.segmenter}_{digest}"
                segmenter = DiskMemoSegmenter(
                    make_segmenter(args.segmenter, **options), Path(args.cache) / "masks" / key
                )
            report = run_eval(
                folder,
                config,
                segmenter=segmenter,
                progress=lambda line, s=scene, q=p: print(f"[{s} P={q:g}] {line}", file=sys.stderr, flush=True),
            )
            figures[f"{p:g}"] = {
                m: {
                    "mean_iou": e["mean_iou"],
                    "miou3d": e["miou3d"],
                    "per_query": e["per_query"],
                    "map_size": e.get("map_size"),
                    "seconds": e["seconds"],
                }
                for m, e in report["methods"].items()
            }
            noise_records[f"{p:g}"] = report["perception_noise"]
            rule = report["protocol"]["rule_text"]
        results[scene] = {"figures": figures, "perception_noise": noise_records, "bars": _bars(figures)}
    table = _table(results, args.label_noise)
    print(table, file=sys.stderr)
    out = {
        "command": "PYTHONPATH=python python3 " + shlex.join(["benchmarks/eval_noise.py", *sys.argv[1:]]),
        "settings": {
            "frames": args.frames,
            "size": [width, height],
            "seed": args.seed,
            "segmenter": args.segmenter,
            "label_noise": args.label_noise,
            "feature_noise": args.feature_noise,
            "semantic_every": args.semantic_every,
            "eval_every": args.eval_every,
            "overrides": args.overrides,
            "preset": "cpu",
            "field": False,
            "rule": rule,
            "note": "oracle = SIMULATED language features from ground truth, with P of the masks of each frame "
            "given another class's feature",
        },
        "table": table,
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
