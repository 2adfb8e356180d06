"""``o2vmap bench perception``: segmenters per frame, embedders per mask (:mod:`o2vmap.bench.perception`)."""

from __future__ import annotations

import argparse
import json
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    from o2vmap.bench.perception import EMBEDDERS, SEGMENTERS

    parser.add_argument("--json", action="store_true", help="print the results as JSON only")
    parser.add_argument("--width", type=int, default=640, help="frame width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="frame height (default 480)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per model after one warm-up run")
    parser.add_argument("--points-per-side", type=int, default=8, help="MobileSAM point grid (default 8)")
    parser.add_argument("--masks", type=int, default=16, help="masks per embedder timing (default 16)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--segmenters", default=",".join(SEGMENTERS), help=f"comma list of {', '.join(SEGMENTERS)}")
    parser.add_argument("--embedders", default=",".join(EMBEDDERS), help=f"comma list of {', '.join(EMBEDDERS)}")


def _names(text: str, allowed: tuple[str, ...], option: str, what: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    for n in names:
        if n not in allowed:
            raise ValueError(f"{option}: unknown {what} {n!r}; choose from {', '.join(allowed)}")
    return names


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the results; returns the exit code."""
    from o2vmap.bench.perception import BARS_MS, EMBEDDERS, SEGMENTERS, run_benchmark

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
    results, cpu_ms = run_benchmark(
        args.width, args.height, args.repeats, args.points_per_side, args.masks, args.device, segmenters, embedders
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
    return 0
