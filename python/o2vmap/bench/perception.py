"""Benchmark of perception (``o2vmap bench perception``): segmenters per frame, embedders per mask.

Timed on this machine, on a 640x480 frame by default.

The frame is scikit-image's coffee photo resized to the asked size. Models are loaded and run once before
timing (warm-up); the figure is the mean of ``--repeats`` timed runs. CLIP runs with random weights (no CLIP
weights ship here): its timing is real, its features are not. ``--json`` prints::

    {"segmenters": {"mobilesam": {"ms_per_frame": .., "masks_per_frame": ..}, "felzenszwalb": {..}},
     "embedders": {"conse": {"ms_per_mask": ..}, "clip": {"ms_per_mask": ..}}}
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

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
