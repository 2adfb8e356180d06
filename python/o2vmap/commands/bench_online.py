"""``o2vmap bench online SCENE``: the previous and the current ``cpu`` preset on the same frames.

See :mod:`o2vmap.bench.online`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _frames(text: str) -> slice:
    from o2vmap.eval.runner import parse_frames

    try:
        return parse_frames(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--frames: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the benchmark's options."""
    from o2vmap.commands.arguments import add_set_option
    from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS

    parser.add_argument("scene", metavar="SCENE", type=Path, help="dataset folder (with gt/ for the IoU)")
    parser.add_argument("--frames", type=_frames, default=slice(None), help="frames to map, A:B:S (default all)")
    parser.add_argument(
        "--segmenter", default=None, choices=SEGMENTERS, help="segmenter of both runs (default: the preset's)"
    )
    parser.add_argument(
        "--embedder", default=None, choices=EMBEDDERS, help="embedder of both runs (default: the preset's)"
    )
    parser.add_argument(
        "--eval-every", type=int, default=5, help="score the IoU on every n-th mapped frame (default 5)"
    )
    add_set_option(parser, "applied to the 'after' run only (today's cpu preset), to try settings against 'before'")
    parser.add_argument("--json", action="store_true", help="print one JSON object (progress goes to stderr)")


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (for the JSON)."""
    parts = ["o2vmap bench online", str(args.scene)]
    frames = args.frames
    if frames != slice(None):
        parts.append(
            "--frames " + ":".join("" if v is None else str(v) for v in (frames.start, frames.stop, frames.step))
        )
    for flag, value in (("--segmenter", args.segmenter), ("--embedder", args.embedder)):
        if value is not None:
            parts.append(f"{flag} {value}")
    if args.eval_every != 5:
        parts.append(f"--eval-every {args.eval_every}")
    parts += [f"--set {item}" for item in args.overrides]
    return " ".join(parts + ["--json"] if args.json else parts)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the figures; returns the exit code."""
    from o2vmap.bench.online import OnlineBenchOptions, run_online_bench

    if args.eval_every < 1:
        raise ValueError(f"--eval-every: expected >= 1, got {args.eval_every}")
    if not args.scene.exists():
        raise ValueError(f"SCENE: no such folder: {args.scene}")
    after = None
    if args.overrides:
        from o2vmap.io.config_file import build_config

        after = build_config("cpu", None, args.overrides)
    options = OnlineBenchOptions(
        after=after,
        after_overrides=list(args.overrides),
        scene=args.scene,
        frames=args.frames,
        segmenter=args.segmenter,
        embedder=args.embedder,
        eval_every=args.eval_every,
    )
    result = run_online_bench(options, progress=lambda line: print(line, file=sys.stderr, flush=True))
    result["command"] = _command(args)
    if args.json:
        print(json.dumps(result))
        return 0
    for key in (
        "fps_before",
        "fps_after",
        "speedup",
        "perceived_before",
        "perceived_after",
        "mean_iou_before",
        "mean_iou_after",
    ):
        if key in result:
            value = result[key]
            print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")
    for name in ("before", "after"):
        run_ = result[name]
        print(f"{name}: {run_['schedule']}; decisions {run_['decisions']}; load {run_['load_average']}")
    return 0
