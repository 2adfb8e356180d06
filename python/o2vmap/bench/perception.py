"""``o2vmap bench perception``: segmenters per 640x480 frame and embedders per mask, timed on this machine.

The frame is scikit-image's coffee photo resized to the asked size. Models are loaded and run once before
timing (warm-up); the figure is the mean of ``--repeats`` timed runs. CLIP runs with random weights (no CLIP
weights ship here): its timing is real, its features are not. ``--json`` prints::

    {"segmenters": {"mobilesam": {"ms_per_frame": .., "masks_per_frame": ..}, "felzenszwalb": {..}},
     "embedders": {"conse": {"ms_per_mask": ..}, "clip": {"ms_per_mask": ..}}}
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import numpy as np

SEGMENTERS = ("mobilesam", "felzenszwalb")
EMBEDDERS = ("conse", "clip")
BARS_MS = {"mobilesam": 6000.0, "conse": 25.0}
"""Bars of issue 4 on this CPU: mobilesam 8x8 ms per frame, conse ms per mask."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    parser.add_argument("--json", action="store_true", help="print the results as JSON only")
    parser.add_argument("--width", type=int, default=640, help="frame width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="frame height (default 480)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per model after one warm-up run")
    parser.add_argument("--points-per-side", type=int, default=8, help="MobileSAM point grid (default 8)")
    parser.add_argument("--masks", type=int, default=16, help="masks per embedder timing (default 16)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--segmenters", default=",".join(SEGMENTERS), help=f"comma list of {', '.join(SEGMENTERS)}")
    parser.add_argument("--embedders", default=",".join(EMBEDDERS), help=f"comma list of {', '.join(EMBEDDERS)}")


def _frame(width: int, height: int) -> np.ndarray:
    import cv2
    from skimage import data

    return cv2.resize(data.coffee(), (width, height), interpolation=cv2.INTER_AREA)


_CPU_MS: dict[str, float] = {}
"""Process CPU milliseconds of the last timing of each backend (printed in the text output)."""


def _time(fn: Callable[[], object], repeats: int, name: str = "") -> tuple[float, object]:
    result = fn()  # warm-up
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        result = fn()
    _CPU_MS[name] = (time.process_time() - cpu) / repeats * 1000.0
    return (time.perf_counter() - start) / repeats * 1000.0, result


def _names(text: str, allowed: tuple[str, ...], what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in allowed:
            raise ValueError(f"unknown {what} {n!r}; choose from {', '.join(allowed)}")
    return names


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the results."""
    from o2vmap.perception import MaskSet, make_embedder, make_segmenter

    if args.repeats < 1 or args.masks < 1:
        raise ValueError("--repeats and --masks must be >= 1")
    rgb = _frame(args.width, args.height)
    results: dict[str, dict[str, dict[str, float]]] = {"segmenters": {}, "embedders": {}}
    mask_sets: dict[str, MaskSet] = {}
    for name in _names(args.segmenters, SEGMENTERS, "segmenter"):
        config: dict[str, object] = {}
        if name == "mobilesam":
            config = {"points_per_side": args.points_per_side, "device": args.device}
        segmenter = make_segmenter(name, **config)
        ms, mask_set = _time(lambda s=segmenter: s.segment(rgb), args.repeats, name)
        assert isinstance(mask_set, MaskSet)
        mask_sets[name] = mask_set
        results["segmenters"][name] = {"ms_per_frame": round(ms, 1), "masks_per_frame": len(mask_set)}
    masks = _masks_for_embedders(rgb, mask_sets, args.masks)
    for name in _names(args.embedders, EMBEDDERS, "embedder"):
        config = {"device": args.device}
        if name == "clip":
            config.update(model_name="ViT-B-16", allow_random_weights=True)
        embedder = make_embedder(name, **config)
        ms, _ = _time(lambda e=embedder: e.encode_masks(rgb, masks), args.repeats, name)
        results["embedders"][name] = {"ms_per_mask": round(ms / len(masks), 2)}
    if args.json:
        print(json.dumps(results))
        return 0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"frame {args.width}x{args.height}, device {args.device}, load average {load:.1f}, {os.cpu_count()} CPUs")
    for name, row in results["segmenters"].items():
        bar = f" (bar {BARS_MS[name]:.0f})" if name in BARS_MS else ""
        cpu = _CPU_MS.get(name, float("nan"))
        print(
            f"segmenter {name:13s} {row['ms_per_frame']:9.1f} ms/frame{bar}  {row['masks_per_frame']} masks  "
            f"(process CPU {cpu:.0f} ms)"
        )
    for name, row in results["embedders"].items():
        bar = f" (bar {BARS_MS[name]:.0f})" if name in BARS_MS else ""
        note = " (random weights: timing only)" if name == "clip" else ""
        cpu = _CPU_MS.get(name, float("nan")) / len(masks)
        print(
            f"embedder  {name:13s} {row['ms_per_mask']:9.2f} ms/mask{bar}{note}  over {len(masks)} masks  "
            f"(process CPU {cpu:.1f} ms/mask)"
        )
    return 0


def _masks_for_embedders(rgb: np.ndarray, mask_sets: dict, count: int):
    """``count`` masks to encode: from the benchmarked segmenters, else a grid of boxes."""
    from o2vmap.perception import MaskSet

    pool = [m for ms in mask_sets.values() for m in ms.masks]
    height, width = rgb.shape[:2]
    rng = np.random.default_rng(0)
    while len(pool) < count:
        x0, y0 = int(rng.integers(0, width // 2)), int(rng.integers(0, height // 2))
        box = np.zeros((height, width), dtype=bool)
        box[y0 : y0 + height // 3, x0 : x0 + width // 3] = True
        pool.append(box)
    return MaskSet.from_masks(np.stack(pool[:count]))
