"""``o2vmap bench perception``: segmenters per 640x480 frame and embedders per mask, timed on this machine.

The frame is scikit-image's coffee photo resized to the asked size. Models are loaded and run once before
timing (warm-up); the figure is the mean of ``--repeats`` timed runs. CLIP runs with random weights (no CLIP
weights ship here): its timing is real, its features are not. ``--json`` prints::

    {"segmenters": {"mobilesam": {"ms_per_frame": .., "masks_per_frame": ..}, "felzenszwalb": {..}},
     "embedders": {"conse": {"ms_per_mask": ..}, "clip": {"ms_per_mask": ..}}}

``--variants default,nopad,enc640,...`` adds MobileSAM speed variants measured against the float baseline in
the same process (see :mod:`o2vmap.bench.perception_variants`) on real frames (``--scene``: any dataset folder;
``--frames A:B:S`` or ``--num-frames`` spread over it; each downscaled to ``--max-side`` as the ``cpu`` preset
does) and ConSE's classifier in torch against onnxruntime; the JSON gets a ``"variants"`` entry
``{"frames": [...], "baseline": row, "variants": {name: row}, "conse": {...}}`` with speed ratios, the masks'
mean matched IoU against the baseline and whether each variant passes the bound.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from o2vmap.bench.perception_variants import COUNT_TOLERANCE, IOU_BOUND, VARIANTS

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
    variants = _names(args.variants, tuple(VARIANTS), "variant")
    rgb = _frame(args.width, args.height)
    results: dict[str, Any] = {"segmenters": {}, "embedders": {}}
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
    if variants:
        results["variants"] = _run_variants(args, variants)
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
    if variants:
        _print_variants(results["variants"])
    return 0


def _print_variants(v: dict) -> None:
    base = v["baseline"]
    print(
        f"MobileSAM variants on {len(v['frames'])} frames (max side {v['max_side']}), in one process; pass: mean "
        f"matched IoU both ways >= {v['iou_bound']} and mask count within {v['count_tolerance']:.0%}"
    )
    print(
        f"{'setting':12s} {'ms/frame':>9s} {'CPU ms':>8s} {'speedup':>7s} {'CPU x':>6s} {'IoU':>6s} {'IoU rev':>7s} "
        f"{'masks':>6s} {'count':>6s} pass"
    )
    print(
        f"{'baseline':12s} {base['ms_per_frame']:9.0f} {base['cpu_ms_per_frame']:8.0f} {1:7.2f} {1:6.2f} {1:6.3f} "
        f"{1:7.3f} {base['masks_per_frame']:6.1f} {1:6.2f} -"
    )
    for name, r in v["variants"].items():
        print(
            f"{name:12s} {r['ms_per_frame']:9.0f} {r['cpu_ms_per_frame']:8.0f} {r['speedup']:7.2f} {r['cpu_speedup']:6.2f} "
            f"{r['mean_matched_iou']:6.3f} {r['mean_matched_iou_reverse']:7.3f} {r['masks_per_frame']:6.1f} "
            f"{r['mask_count_ratio']:6.2f} {'yes' if r['passes'] else 'no'}"
        )
    c = v["conse"]
    print(
        f"conse classifier over {c['masks']} masks: torch {c['torch']['ms_per_mask']:.1f} ms/mask, onnxruntime "
        f"{c['onnxruntime']['ms_per_mask']:.1f} ms/mask (x{c['onnxruntime']['speedup']:.2f}, CPU "
        f"x{c['onnxruntime']['cpu_speedup']:.2f}), max feature difference {c['onnxruntime']['max_abs_diff']:.1e}"
    )


def _variant_frames(args: argparse.Namespace) -> tuple[list[int], list[np.ndarray]]:
    """Indices and full-resolution RGB of the variant frames (the coffee frame without ``--scene``)."""
    if args.scene is None:
        return [0], [_frame(args.width, args.height)]
    from o2vmap.datasets import load

    dataset = load(args.scene)
    if len(dataset) == 0:
        raise ValueError(f"--scene {args.scene}: no frames")
    if args.frames:
        parts = args.frames.split(":")
        if len(parts) not in (2, 3) or not all(p.strip().lstrip("-").isdigit() for p in parts if p.strip()):
            raise ValueError(f"--frames: expected A:B or A:B:S, got {args.frames!r}")
        start, stop, *step = (int(p) if p.strip() else None for p in parts)
        indices = list(range(len(dataset)))[slice(start, stop, step[0] if step else None)]
    else:
        if args.num_frames < 1:
            raise ValueError(f"--num-frames must be >= 1, got {args.num_frames}")
        indices = sorted(set(np.linspace(0, len(dataset) - 1, args.num_frames).round().astype(int).tolist()))
    if not indices:
        raise ValueError(f"--frames {args.frames!r} selects no frame of the {len(dataset)} in {args.scene}")
    return indices, [dataset[i].rgb for i in indices]


def _run_variants(args: argparse.Namespace, names: list[str]) -> dict:
    import torch

    from o2vmap.bench.perception_variants import compare_conse, compare_variants, downscale
    from o2vmap.perception.config import MobileSamConfig
    from o2vmap.semantic.perceive import upscale_masks

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    indices, full = _variant_frames(args)
    frames = [downscale(rgb, args.max_side) for rgb in full]
    config = MobileSamConfig(points_per_side=args.points_per_side, threads=args.threads)
    out, base = compare_variants(frames, names, config, args.iou_bound, args.count_tolerance)
    # ConSE on the baseline's masks at full resolution, as the mapper embeds them
    full_masks = [upscale_masks(m, *f.shape[:2]) for m, f in zip(base, full, strict=True)]
    out["conse"] = compare_conse(full, full_masks, args.threads)
    out["frames"] = indices
    out["max_side"] = args.max_side
    out["iou_bound"] = args.iou_bound
    out["count_tolerance"] = args.count_tolerance
    return out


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
