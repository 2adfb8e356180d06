"""Mean IoU against the number of perceived frames, for the every-n-th and the novelty schedule, on every built-in scene.

Usage (from the repository root, with ``PYTHONPATH=python``)::

    python3 benchmarks/online_curve.py --out benchmarks/results/online_curve_gt_oracle.json
    python3 benchmarks/online_curve.py --segmenter felzenszwalb --embedder conse \\
        --out benchmarks/results/online_curve_felzenszwalb_conse.json

Each scene (``o2vmap sim make --scene NAME``, default 60 frames at 320x240, seed 0) is rendered into a temporary
folder; every frame is segmented and embedded once (:class:`o2vmap.eval.cache.PerceptionCache`), and each schedule
setting maps all frames with the cached perception, in line (no worker thread: the frames perceived do not depend
on timing), without the field; then each scene query's relevance is rendered at every ``--eval-every``-th frame
with its measured depth and scored like ``o2vmap bench online`` (mean over queries of the pooled 2D IoU, argmax
rule). Sweeps: ``every`` with n in ``--every``; ``novelty`` with each threshold in ``--thresholds`` and the
``cpu`` preset's gaps (and with ``min_gap`` 1). Prints and writes one JSON object: per scene and setting the
perceived frames and the mean IoU; ``--markdown PATH`` also writes the curve as tables (``--render JSON``
writes the tables of an earlier result without mapping).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _mean_iou(mapper: Any, frames: list[Any], objects: dict[int, Any], queries: list[Any]) -> float | None:
    from o2vmap.eval.baseline2d import decide
    from o2vmap.eval.metrics2d import QueryIoU, query_targets
    from o2vmap.eval.runner import render_queries

    texts = [q.text for q in queries]
    score = QueryIoU(texts)
    for frame in frames:
        score.add(
            decide(render_queries(mapper, texts, frame), "argmax"), query_targets(frame.instances, objects, queries)
        )
    return score.summary()["mean_iou"]


def _settings(every: list[int], thresholds: list[float]) -> list[tuple[str, dict[str, Any]]]:
    from o2vmap.config import MapperConfig

    gaps = MapperConfig.preset("cpu").perception.novelty
    out: list[tuple[str, dict[str, Any]]] = [(f"every {n}", {"schedule": "every", "semantic_every": n}) for n in every]
    for min_gap in sorted({gaps.min_gap, 1}):
        for t in thresholds:
            out.append(
                (
                    f"novelty {t:g} gap {min_gap}..{gaps.max_gap}",
                    {"schedule": "novelty", "threshold": t, "min_gap": min_gap, "max_gap": gaps.max_gap},
                )
            )
    return out


def run_scene(name: str, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    """Every setting on one scene."""
    from o2vmap.config import MapperConfig
    from o2vmap.datasets import load
    from o2vmap.datasets.sim import make_scene
    from o2vmap.eval.cache import CachedEmbedder, CachedSegmenter, PerceptionCache
    from o2vmap.eval.metrics2d import scene_queries
    from o2vmap.eval.runner import backend_options
    from o2vmap.mapper import Mapper
    from o2vmap.perception import make_embedder, make_segmenter

    width, height = (int(v) for v in args.size.split("x"))
    scene = make_scene(root / name, name, args.frames, args.seed, width, height, overwrite=True)
    dataset = load(scene)
    frames = list(dataset)
    objects = {int(k): v for k, v in dataset.ground_truth.objects.items()}
    classes = {k: str(v["class"]) for k, v in objects.items()}
    queries = scene_queries(dataset.ground_truth.queries, objects)
    preset = MapperConfig.preset("cpu")
    pc = preset.perception
    seg = make_segmenter(args.segmenter, **backend_options(args.segmenter, {}, pc.segmenter, pc.segmenter_kwargs()))
    emb = make_embedder(args.embedder, **backend_options(args.embedder, {}, pc.embedder, pc.embedder_kwargs()))
    cache = PerceptionCache(seg, emb, classes, max_side=pc.max_side, min_mask_area=pc.min_mask_area)
    cache.register(frames)
    eval_frames = frames[:: args.eval_every]
    rows = []
    for label, setting in _settings(args.every, args.thresholds):
        config = MapperConfig.preset("cpu")
        config.field.enabled = False
        config.perception.background = False
        config.perception.max_side, config.perception.min_mask_area = 0, 0.0  # applied once by the cache
        config.perception.schedule = setting["schedule"]
        if setting["schedule"] == "every":
            config.semantic_every = setting["semantic_every"]
        else:
            nc = config.perception.novelty
            nc.threshold, nc.min_gap, nc.max_gap = setting["threshold"], setting["min_gap"], setting["max_gap"]
        mapper = Mapper(
            config.validate(), segmenter=CachedSegmenter(cache), embedder=CachedEmbedder(cache), classes=classes
        )
        perceived = [s["frame"] for s in (mapper.add_frame(f) for f in frames) if s["semantic"]]
        mapper.flush()
        iou = _mean_iou(mapper, eval_frames, objects, queries)
        rows.append(
            {"setting": label, **setting, "perceived": len(perceived), "perceived_frames": perceived, "mean_iou": iou}
        )
        print(f"{name:10s} {label:28s} perceived {len(perceived):3d}  mean IoU {iou:.4f}", file=sys.stderr, flush=True)
    return {"frames": len(frames), "size": [width, height], "queries": [q.text for q in queries], "rows": rows}


def markdown(result: dict[str, Any]) -> str:
    """The curve as one markdown table per scene: setting, perceived frames, mean IoU (sorted by perceived)."""
    lines = [
        "# Mean IoU against perceived frames",
        "",
        f"Command: `{result['command']}`",
        "",
        f"Segmenter `{result['segmenter']}`, embedder `{result['embedder']}`"
        + (" (SIMULATED features from ground truth)" if result.get("simulated_features") else "")
        + f"; {result['protocol']}.",
    ]
    for name, scene in result["scenes"].items():
        width, height = scene["size"]
        lines += ["", f"## {name} ({scene['frames']} frames, {width}x{height})", ""]
        lines += ["| setting | perceived | mean IoU |", "|---|---:|---:|"]
        for row in sorted(scene["rows"], key=lambda r: (r["schedule"], r["perceived"])):
            iou = "-" if row["mean_iou"] is None else f"{row['mean_iou']:.4f}"
            lines.append(f"| {row['setting']} | {row['perceived']} | {iou} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the sweep on the chosen scenes and write the JSON."""
    from o2vmap.datasets.sim_scenes import SCENES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma list of built-in scenes (default all)")
    parser.add_argument("--frames", type=int, default=60, help="frames per scene (default 60, as sim make)")
    parser.add_argument("--size", default="320x240", help="WxH (default 320x240, as sim make)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--segmenter", default="gt")
    parser.add_argument("--embedder", default="oracle")
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--every", default="1,2,3,4,6,8,10,15,20,30", help="n of the every-n-th settings")
    parser.add_argument("--thresholds", default="0.05,0.1,0.15,0.2,0.3,0.4,0.5,0.6", help="novelty thresholds")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the curve as markdown tables here")
    parser.add_argument("--render", type=Path, default=None, help="only write --markdown of this earlier JSON result")
    args = parser.parse_args(argv)
    if args.render is not None:
        if args.markdown is None:
            parser.error("--render needs --markdown")
        args.markdown.write_text(markdown(json.loads(args.render.read_text())))
        return 0
    args.every = [int(v) for v in args.every.split(",")]
    args.thresholds = [float(v) for v in args.thresholds.split(",")]
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="o2v_curve_") as tmp:
        scenes = {name: run_scene(name, args, Path(tmp)) for name in args.scenes.split(",")}
    result = {
        "command": "python3 benchmarks/online_curve.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "segmenter": args.segmenter,
        "embedder": args.embedder,
        "simulated_features": args.embedder == "oracle",
        "eval_every": args.eval_every,
        "protocol": "in-line perception (no timing), no field; relevance rendered with measured depth; argmax rule; "
        "mean over queries of pooled 2D IoU at every eval_every-th frame",
        "scenes": scenes,
        "seconds": time.perf_counter() - start,
    }
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    if args.markdown is not None:
        args.markdown.write_text(markdown(result))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
