"""``o2vmap bench perception``: segmenters per frame, embedders per mask (:mod:`o2vmap.bench.perception`)."""

from __future__ import annotations

import argparse
import json
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    from o2vmap.bench.perception import EMBEDDERS, SEGMENTERS
    from o2vmap.bench.perception_variants import COUNT_TOLERANCE, IOU_BOUND, VARIANTS

    parser.add_argument("--json", action="store_true", help="print the results as JSON only")
    parser.add_argument("--width", type=int, default=640, help="frame width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="frame height (default 480)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per model after one warm-up run")
    parser.add_argument("--points-per-side", type=int, default=8, help="MobileSAM point grid (default 8)")
    parser.add_argument("--masks", type=int, default=16, help="masks per embedder timing (default 16)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--segmenters", default=",".join(SEGMENTERS), help=f"comma list of {', '.join(SEGMENTERS)}")
    parser.add_argument("--embedders", default=",".join(EMBEDDERS), help=f"comma list of {', '.join(EMBEDDERS)}")
    parser.add_argument(
        "--variants",
        default="",
        help=f"MobileSAM variants against the float baseline: comma list of {', '.join(VARIANTS)}",
    )
    parser.add_argument(
        "--scene", default=None, help="dataset folder of the variant frames (default: the coffee frame)"
    )
    parser.add_argument("--frames", default=None, help="variant frames as A:B:S (default: --num-frames spread evenly)")
    parser.add_argument("--num-frames", type=int, default=20, help="variant frames spread over the scene (default 20)")
    parser.add_argument("--max-side", type=int, default=320, help="variant frames downscaled to this side (0: none)")
    parser.add_argument("--threads", type=int, default=1, help="torch and onnxruntime intra-op threads (default 1)")
    parser.add_argument("--iou-bound", type=float, default=IOU_BOUND, help=f"passing mean matched IoU ({IOU_BOUND})")
    parser.add_argument(
        "--count-tolerance", type=float, default=COUNT_TOLERANCE, help=f"passing mask count change ({COUNT_TOLERANCE})"
    )


def _names(text: str, allowed: tuple[str, ...], option: str, what: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    for n in names:
        if n not in allowed:
            raise ValueError(f"{option}: unknown {what} {n!r}; choose from {', '.join(allowed)}")
    return names


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the results; returns the exit code."""
    from o2vmap.bench.perception import (
        BARS_MS,
        EMBEDDERS,
        SEGMENTERS,
        print_variants,
        run_benchmark,
        run_variants,
        variant_frames,
    )
    from o2vmap.bench.perception_variants import VARIANTS

    if args.width < 8 or args.height < 8:
        raise ValueError(f"--width, --height: expected >= 8, got {args.width}x{args.height}")
    if args.repeats < 1:
        raise ValueError(f"--repeats: expected >= 1, got {args.repeats}")
    if args.masks < 1:
        raise ValueError(f"--masks: expected >= 1, got {args.masks}")
    if args.points_per_side < 1:
        raise ValueError(f"--points-per-side: expected >= 1, got {args.points_per_side}")
    segmenters = _names(args.segmenters, SEGMENTERS, "--segmenters", "segmenter")
    embedders = _names(args.embedders, EMBEDDERS, "--embedders", "embedder")
    variants = _names(args.variants, tuple(VARIANTS), "--variants", "variant")
    if args.max_side < 0:
        raise ValueError(f"--max-side: expected >= 0, got {args.max_side}")
    if not 0.0 <= args.iou_bound <= 1.0:
        raise ValueError(f"--iou-bound: expected a number in [0, 1], got {args.iou_bound}")
    if args.count_tolerance < 0:
        raise ValueError(f"--count-tolerance: expected >= 0, got {args.count_tolerance}")
    results, cpu_ms = run_benchmark(
        args.width, args.height, args.repeats, args.points_per_side, args.masks, args.device, segmenters, embedders
    )
    if variants:
        frames = variant_frames(args.scene, args.frames, args.num_frames, args.width, args.height)
        results["variants"] = run_variants(
            variants, frames, args.max_side, args.threads, args.points_per_side, args.iou_bound, args.count_tolerance
        )
    if args.json:
        print(json.dumps(results))
        return 0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"frame {args.width}x{args.height}, device {args.device}, load average {load:.1f}, {os.cpu_count()} CPUs")
    for name, row in results["segmenters"].items():
        bar = f" (bar {BARS_MS[name]:.0f})" if name in BARS_MS else ""
        cpu = cpu_ms.get(name, float("nan"))
        print(
            f"segmenter {name:13s} {row['ms_per_frame']:9.1f} ms/frame{bar}  {row['masks_per_frame']} masks  "
            f"(process CPU {cpu:.0f} ms)"
        )
    for name, row in results["embedders"].items():
        bar = f" (bar {BARS_MS[name]:.0f})" if name in BARS_MS else ""
        note = " (random weights: timing only)" if name == "clip" else ""
        cpu = cpu_ms.get(name, float("nan")) / args.masks
        print(
            f"embedder  {name:13s} {row['ms_per_mask']:9.2f} ms/mask{bar}{note}  over {args.masks} masks  "
            f"(process CPU {cpu:.1f} ms/mask)"
        )
    if variants:
        print_variants(results["variants"])
    return 0
