"""Benchmark of perception (``o2vmap bench perception``): segmenters per frame, embedders per mask.

Timed on this machine, on a 640x480 frame by default.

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

import time
from collections.abc import Callable

import numpy as np

from o2vmap.bench.perception_variants import COUNT_TOLERANCE, IOU_BOUND

SEGMENTERS = ("mobilesam", "felzenszwalb")
EMBEDDERS = ("conse", "clip")
BARS_MS = {"mobilesam": 6000.0, "conse": 25.0}
"""Bars of issue 4 on this CPU: mobilesam 8x8 ms per frame, conse ms per mask."""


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


def run_benchmark(
    width: int = 640,
    height: int = 480,
    repeats: int = 2,
    points_per_side: int = 8,
    masks: int = 16,
    device: str = "cpu",
    segmenters: tuple[str, ...] = SEGMENTERS,
    embedders: tuple[str, ...] = EMBEDDERS,
) -> tuple[dict[str, dict[str, dict[str, float]]], dict[str, float]]:
    """Time the segmenters per frame and the embedders per mask.

    Args:
        width: Frame width.
        height: Frame height.
        repeats: Timed runs per model after one warm-up run.
        points_per_side: MobileSAM point grid.
        masks: Masks per embedder timing.
        device: Torch device.
        segmenters: Names from :data:`SEGMENTERS`.
        embedders: Names from :data:`EMBEDDERS`.

    Returns:
        ``(results, cpu_ms)``: ``{"segmenters": {name: {"ms_per_frame", "masks_per_frame"}}, "embedders": {name:
        {"ms_per_mask"}}}`` and the process CPU milliseconds of each backend's timed run (per frame or per
        embedder call).

    Raises:
        ValueError: An unknown backend name, or ``repeats`` / ``masks`` < 1.
    """
    from o2vmap.perception import MaskSet, make_embedder, make_segmenter

    if repeats < 1 or masks < 1:
        raise ValueError("--repeats and --masks must be >= 1")
    _check_names(segmenters, SEGMENTERS, "segmenter")
    _check_names(embedders, EMBEDDERS, "embedder")
    rgb = _frame(width, height)
    results: dict[str, dict[str, dict[str, float]]] = {"segmenters": {}, "embedders": {}}
    mask_sets: dict[str, MaskSet] = {}
    for name in segmenters:
        config: dict[str, object] = {}
        if name == "mobilesam":
            config = {"points_per_side": points_per_side, "device": device}
        segmenter = make_segmenter(name, **config)
        ms, mask_set = _time(lambda s=segmenter: s.segment(rgb), repeats, name)
        assert isinstance(mask_set, MaskSet)
        mask_sets[name] = mask_set
        results["segmenters"][name] = {"ms_per_frame": round(ms, 1), "masks_per_frame": len(mask_set)}
    chosen = _masks_for_embedders(rgb, mask_sets, masks)
    for name in embedders:
        config = {"device": device}
        if name == "clip":
            config.update(model_name="ViT-B-16", allow_random_weights=True)
        embedder = make_embedder(name, **config)
        ms, _ = _time(lambda e=embedder: e.encode_masks(rgb, chosen), repeats, name)
        results["embedders"][name] = {"ms_per_mask": round(ms / len(chosen), 2)}
    return results, dict(_CPU_MS)


def _check_names(names: tuple[str, ...], allowed: tuple[str, ...], what: str) -> None:
    for n in names:
        if n not in allowed:
            raise ValueError(f"unknown {what} {n!r}; choose from {', '.join(allowed)}")


def print_variants(v: dict) -> None:
    """Print the table of :func:`run_variants`' result."""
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


def variant_frames(
    scene: str | None, frames: str | None, num_frames: int, width: int, height: int
) -> tuple[list[int], list[np.ndarray]]:
    """Indices and full-resolution RGB of the variant frames (without ``scene``: the coffee frame).

    Args:
        scene: Dataset folder, or None for the coffee frame.
        frames: ``A:B`` or ``A:B:S`` (see :func:`o2vmap.io.frame_selection.parse_frames`), or None for
            ``num_frames`` spread evenly over the scene.
        num_frames: Frames spread over the scene without ``frames``.
        width: Coffee frame width.
        height: Coffee frame height.

    Raises:
        ValueError: An empty scene, a bad ``frames`` or ``num_frames``, or a selection without frames.
    """
    if scene is None:
        return [0], [_frame(width, height)]
    from o2vmap.datasets import load
    from o2vmap.io.frame_selection import parse_frames

    dataset = load(scene)
    if len(dataset) == 0:
        raise ValueError(f"--scene {scene}: no frames")
    if frames:
        indices = list(range(len(dataset)))[parse_frames(frames)]
    else:
        if num_frames < 1:
            raise ValueError(f"--num-frames: expected >= 1, got {num_frames}")
        indices = sorted(set(np.linspace(0, len(dataset) - 1, num_frames).round().astype(int).tolist()))
    if not indices:
        raise ValueError(f"--frames {frames!r} selects no frame of the {len(dataset)} in {scene}")
    return indices, [dataset[i].rgb for i in indices]


def run_variants(
    names: tuple[str, ...],
    frames: tuple[list[int], list[np.ndarray]],
    max_side: int,
    threads: int,
    points_per_side: int,
    iou_bound: float = IOU_BOUND,
    count_tolerance: float = COUNT_TOLERANCE,
) -> dict:
    """MobileSAM speed variants against the float baseline on the same frames, and ConSE torch vs onnxruntime.

    Args:
        names: Variant names from :data:`o2vmap.bench.perception_variants.VARIANTS`.
        frames: ``(indices, rgb frames)`` from :func:`variant_frames`.
        max_side: Frames are downscaled to this longer side before segmenting (0: none).
        threads: torch and onnxruntime intra-op threads.
        points_per_side: MobileSAM point grid.
        iou_bound: Passing mean matched IoU against the baseline.
        count_tolerance: Passing relative change of the mask count.

    Raises:
        ValueError: ``threads`` < 1.
    """
    import torch

    from o2vmap.bench.perception_variants import compare_conse, compare_variants, downscale
    from o2vmap.perception.config import MobileSamConfig
    from o2vmap.semantic.perceive import upscale_masks

    if threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {threads}")
    torch.set_num_threads(threads)
    indices, full = frames
    small = [downscale(rgb, max_side) for rgb in full]
    config = MobileSamConfig(points_per_side=points_per_side, threads=threads)
    out, base = compare_variants(small, list(names), config, iou_bound, count_tolerance)
    # ConSE on the baseline's masks at full resolution, as the mapper embeds them
    full_masks = [upscale_masks(m, *f.shape[:2]) for m, f in zip(base, full, strict=True)]
    out["conse"] = compare_conse(full, full_masks, threads)
    out["frames"] = indices
    out["max_side"] = max_side
    out["iou_bound"] = iou_bound
    out["count_tolerance"] = count_tolerance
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
