"""Benchmark of online mapping with perception (``o2vmap bench online SCENE``): previous vs current ``cpu`` preset.

Both runs map the same frames in one process (read into memory first: reading and decoding images is not timed).
``before`` is the ``cpu`` preset as it was when issue 21 was filed (:func:`previous_cpu_config`): every 10th frame
perceived in the worker thread, ``add_frame`` waiting when more than one frame waits, AND the previous perception
pipeline as far as its settings still exist as options (:data:`PREVIOUS_PIPELINE`: the MobileSAM image encoder in
torch on the padded square input in float, 64 point prompts per decoder batch, the ConSE classifier in torch).
``after`` is today's :meth:`MapperConfig.preset("cpu") <o2vmap.config.MapperConfig.preset>` (the novelty schedule,
never waiting, the padded int8 onnxruntime encoder, the onnxruntime classifier, 16 prompts per batch). Each run's segmenter and embedder are built from its own
config (with its own thread settings) and run once, untimed, on a mirrored copy of the first frame (so that
loading, one-time exports and first-call costs count in neither run, and no embedding memo carries over into a
timed frame); so the gains of both issue sections count. What the ``before`` pipeline cannot restore: the decoder
graph of before this round (whole 64 x 64 grid upscaled, then cropped) is gone as an option; both runs use
today's (valid-region upscaling, the same masks and faster), which makes ``before`` faster than it was, so the
measured speedup is if anything an underestimate. ``--segmenter`` / ``--embedder`` replace the backend in both
runs (the previous pipeline's settings then apply only where they are the chosen backend's). The new preset maps
first, so a one-time cost left in the process falls on it, not on the reference.

Figures: ``fps_*`` = mapped frames / wall seconds from the first ``add_frame`` to the end of ``flush`` (the wait
for the last perception included), ``speedup = fps_after / fps_before``, ``perceived_*`` = frames whose perception
was integrated. On a scene with ground truth (``gt/``): ``mean_iou_*``, the mean over the scene's queries of the
pooled 2D IoU (sum of intersections / sum of unions, :mod:`o2vmap.eval.metrics2d`) over every ``eval_every``-th
mapped frame, each query's relevance rendered at the frame's pose with its measured depth and turned into masks
by the evaluation's ``argmax`` rule (:func:`o2vmap.eval.baseline2d.decide`), scored after the whole run. The
machine's load average is reported with each run: timings on a shared machine depend on it. The JSON's
``before_pipeline`` says what ``before`` ran.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame, load

PREVIOUS_PIPELINE: dict[str, dict[str, Any]] = {
    "mobilesam": {"encoder_backend": "torch", "points_per_batch": 64, "pad_to_square": True, "encoder_int8": False},
    "conse": {"backend": "torch"},
}
"""The perception settings of the ``cpu`` preset before issue 21 that still exist as options, by backend: the
MobileSAM image encoder in torch (no onnxruntime encoder existed) on the padded square input in float, 64 prompts
per decoder batch (the default then), the ConSE classifier in torch (no onnxruntime classifier existed)."""


def previous_cpu_config() -> MapperConfig:
    """The ``cpu`` preset as it was when issue 21 was filed: every 10th frame, ``add_frame`` waits, torch perception.

    Today's preset with its perception scheduling set back to what it was (every 10th frame in one worker thread,
    ``add_frame`` waiting when more than one frame waits) and the perception pipeline settings of
    :data:`PREVIOUS_PIPELINE`; the field, the point grid, ``max_side`` and the thread count (1) are the same as today's.
    """
    config = MapperConfig.preset("cpu")
    pc = config.perception
    pc.background = True
    pc.max_pending = 1
    pc.schedule = "every"
    pc.when_busy = "wait"
    config.semantic_every = 10
    config.num_threads = 1
    _apply_previous_pipeline(config)
    return config.validate()


def _apply_previous_pipeline(config: MapperConfig) -> None:
    for backend, settings in PREVIOUS_PIPELINE.items():
        pc = config.perception
        section = getattr(pc.segmenters, backend) if hasattr(pc.segmenters, backend) else getattr(pc.embedders, backend)
        for key, value in settings.items():
            setattr(section, key, value)


def before_pipeline(config: MapperConfig) -> dict[str, Any]:
    """What the ``before`` run's perception is: schedule, backends and the previous settings that apply to them."""
    pc = config.perception
    embedder = "conse" if pc.embedder == "auto" else pc.embedder
    applied = {b: v for b, v in PREVIOUS_PIPELINE.items() if b in (pc.segmenter, embedder)}
    return {
        "schedule": _schedule_text(config),
        "segmenter": pc.segmenter,
        "embedder": pc.embedder,
        "previous_settings": applied,
        "not_restored": "the decoder graph of before this round (whole-grid upscaling); today's is used in both runs",
    }


@dataclass
class OnlineBenchOptions:
    """What ``o2vmap bench online`` maps and scores (its command-line options)."""

    scene: Path
    """A dataset folder any reader of :func:`o2vmap.datasets.load` takes (``gt/`` for the IoU)."""
    frames: slice = field(default_factory=lambda: slice(None))
    """Frames of the dataset to map, ``A:B:S``."""
    segmenter: str | None = None
    """Segmenter replacing the preset's in both runs (its settings as the preset has them)."""
    embedder: str | None = None
    """Embedder replacing the preset's in both runs."""
    eval_every: int = 5
    """Score the IoU on every n-th mapped frame."""
    after: MapperConfig | None = None
    """The config of the ``after`` run; None: today's ``cpu`` preset."""
    after_overrides: list[str] = field(default_factory=list)
    """How ``after`` differs from today's preset (``--set`` items; reported in the JSON)."""


def run_online_bench(options: OnlineBenchOptions, progress: Any = None) -> dict[str, Any]:
    """Map the frames with the previous and the current ``cpu`` preset and compare.

    Args:
        options: The scene, frames and backends.
        progress: Called with a line of text at each stage (None: silent).

    Returns:
        The figures (see the module docstring) and per-run details (``before``, ``after``: seconds per stage,
        the schedule's decisions, load average, process CPU seconds).

    Raises:
        ValueError: ``eval_every`` < 1, a selection with no frame, an unknown backend.
    """
    say = progress or (lambda line: None)
    if options.eval_every < 1:
        raise ValueError(f"eval_every: expected >= 1, got {options.eval_every}")
    before_config = previous_cpu_config()
    after_config = options.after.validate() if options.after is not None else MapperConfig.preset("cpu")
    for config in (before_config, after_config):
        if options.segmenter is not None:
            config.perception.segmenter = options.segmenter  # type: ignore[assignment]
        if options.embedder is not None:
            config.perception.embedder = options.embedder  # type: ignore[assignment]
        config.validate()
    dataset = load(options.scene)
    say(f"reading frames {_frames_text(options.frames)} of {options.scene}")
    frames: list[Frame] = list(dataset[options.frames])
    if not frames:
        raise ValueError(f"frames {_frames_text(options.frames)} selects no frame of {len(dataset)}")
    gt = dataset.ground_truth
    objects = {int(k): v for k, v in gt.objects.items()} if gt is not None and gt.objects else {}
    classes = {k: str(v["class"]) for k, v in objects.items()}
    queries = list(gt.queries or []) if gt is not None else []
    scored = bool(objects) and all(f.instances is not None for f in frames[:: options.eval_every])

    models: dict[str, tuple[Any, Any]] = {}
    warm: dict[str, float] = {}
    threads: dict[str, Any] = {}
    for name, config in (("after", after_config), ("before", before_config)):
        models[name], warm[name], threads[name] = _build_models(config, frames[0], classes)
        say(f"{name}: built {_model_names(models[name])}; warm-up perception of one frame {warm[name]:.1f} s")

    runs: dict[str, dict[str, Any]] = {}
    for name, config in (("after", after_config), ("before", before_config)):
        say(f"{name}: mapping {len(frames)} frames ({_schedule_text(config)})")
        segmenter, embedder = models[name]
        runs[name] = _map_run(
            config, frames, segmenter, embedder, classes, objects if scored else None, queries, options
        )
        runs[name]["models"] = _model_names(models[name])
        runs[name]["perception_threads"] = threads[name]
        runs[name]["warmup_perception_seconds"] = warm[name]
        say(
            f"{name}: {runs[name]['fps']:.3f} frames/s, {runs[name]['perceived']} perceived"
            + (f", mean IoU {runs[name]['mean_iou']:.3f}" if runs[name].get("mean_iou") is not None else "")
        )
    before, after = runs["before"], runs["after"]
    out: dict[str, Any] = {
        "scene": str(options.scene),
        "frames": _frames_text(options.frames),
        "mapped_frames": len(frames),
        "size": [frames[0].width, frames[0].height],
        "segmenter": _model_names(models["after"])["segmenter"],
        "embedder": _model_names(models["after"])["embedder"],
        "simulated_features": bool(getattr(models["after"][1], "simulated", False)),
        "before_pipeline": before_pipeline(before_config),
        "after_overrides": list(options.after_overrides),
        "fps_before": before["fps"],
        "fps_after": after["fps"],
        "speedup": after["fps"] / before["fps"] if before["fps"] > 0 else None,
        "perceived_before": before["perceived"],
        "perceived_after": after["perceived"],
    }
    if scored:
        out["mean_iou_before"] = before["mean_iou"]
        out["mean_iou_after"] = after["mean_iou"]
        ratio = None
        if before["mean_iou"] and after["mean_iou"] is not None:
            ratio = after["mean_iou"] / before["mean_iou"]
        out["iou_ratio"] = ratio
        out["eval_every"] = options.eval_every
        out["iou_protocol"] = (
            "mean over queries of pooled 2D IoU at every eval_every-th mapped frame; relevance rendered with the "
            "frame's measured depth, argmax rule (threshold 0.5), scored after mapping"
        )
    out["warmup_perception_seconds"] = warm
    out["load_average_1_5_15"] = _loads()
    out["cpus"] = os.cpu_count()
    out["order"] = ["after", "before"]
    out["before"] = before
    out["after"] = after
    return out


def _build_models(config: MapperConfig, first: Frame, classes: dict[int, str]) -> tuple[tuple[Any, Any], float, Any]:
    """The run's segmenter and embedder built from its config as the mapper builds them, and one untimed warm-up.

    The warm-up perceives a mirrored copy of the first frame: every first-call cost is paid, and the segmenter's
    embedding memo holds no image a timed frame has.
    """
    from o2vmap import _core
    from o2vmap.perception.registry import build_embedder, build_segmenter
    from o2vmap.perception.threads import perception_threads
    from o2vmap.semantic.perceive import perceive

    if config.num_threads:  # the thread settings the mapper applies before it builds its models
        import cv2
        import torch

        torch.set_num_threads(int(config.num_threads))
        _core.set_num_threads(int(config.num_threads))
        cv2.setNumThreads(int(config.num_threads))
    pc = config.perception
    segmenter = build_segmenter(pc.segmenter, pc.segmenters)
    embedder = build_embedder(pc.embedder, pc.embedders)
    mirrored = None if first.instances is None else np.ascontiguousarray(first.instances[:, ::-1])
    t = time.perf_counter()
    perceive(
        np.ascontiguousarray(first.rgb[:, ::-1]),
        segmenter,
        embedder,
        instances=mirrored,
        classes=classes,
        max_side=pc.max_side,
        min_mask_area=pc.min_mask_area,
    )
    return (segmenter, embedder), time.perf_counter() - t, perception_threads(segmenter, embedder)


def _model_names(models: tuple[Any, Any]) -> dict[str, Any]:
    """Names of a run's segmenter and embedder with their runtimes (``encoder_backend``, ``backend``, batch)."""
    segmenter, embedder = models
    out: dict[str, Any] = {
        "segmenter": getattr(segmenter, "name", type(segmenter).__name__),
        "embedder": getattr(embedder, "name", type(embedder).__name__),
    }
    for key in ("encoder_backend", "decoder_backend", "points_per_batch"):
        if hasattr(segmenter, key):
            out[f"segmenter_{key}"] = getattr(segmenter, key)
    if hasattr(embedder, "backend"):
        out["embedder_backend"] = embedder.backend
    return out


def _map_run(
    config: MapperConfig,
    frames: list[Frame],
    segmenter: Any,
    embedder: Any,
    classes: dict[int, str],
    objects: dict[int, Any] | None,
    queries: list[Any],
    options: OnlineBenchOptions,
) -> dict[str, Any]:
    """Map the frames with one config; timed from the first ``add_frame`` to the end of ``flush``."""
    from o2vmap.mapper import Mapper

    mapper = Mapper(config, segmenter=segmenter, embedder=embedder, classes=classes)
    try:
        load_start = _load()
        cpu = time.process_time()
        start = time.perf_counter()
        integrated: list[int] = []
        for frame in frames:
            integrated += mapper.add_frame(frame)["integrated"]
        integrated += mapper.flush()["integrated"]
        wall = time.perf_counter() - start
        cpu = time.process_time() - cpu
        summary = mapper.summary()
        run: dict[str, Any] = {
            "schedule": _schedule_text(config),
            "seconds": wall,
            "fps": len(frames) / wall if wall > 0 else float("nan"),
            "perceived": int(mapper.semantic_frames),
            "perceived_frames": [int(i) for i in integrated],
            "decisions": summary["perception"]["decisions"],
            "replaced": summary["perception"]["replaced"],
            "stage_seconds": {k: round(v, 3) for k, v in sorted(summary["seconds"].items())},
            "process_cpu_seconds": cpu,
            "load_average": [load_start, _load()],
            "leaves": summary["leaves"],
            "instances": summary["instances"],
            "threads": config.num_threads,
        }
        if objects is not None:
            run.update(_score(mapper, frames[:: options.eval_every], objects, queries))
        return run
    finally:
        mapper.close()


def _score(mapper: Any, frames: list[Frame], objects: dict[int, Any], gt_queries: list[Any]) -> dict[str, Any]:
    """Mean pooled IoU of the scene's queries at the given frames (see the module docstring)."""
    from o2vmap.eval.baseline2d import decide
    from o2vmap.eval.metrics2d import QueryIoU, query_targets, scene_queries
    from o2vmap.eval.runner import render_queries

    queries = scene_queries(gt_queries, objects)
    texts = [q.text for q in queries]
    score = QueryIoU(texts)
    for frame in frames:
        relevance = render_queries(mapper, texts, frame)
        score.add(decide(relevance, "argmax"), query_targets(frame.instances, objects, queries))
    summary = score.summary()
    return {"mean_iou": summary["mean_iou"], "per_query_iou": summary.get("per_query")}


def _schedule_text(config: MapperConfig) -> str:
    pc = config.perception
    if pc.schedule == "every":
        rule = f"every {config.semantic_every}th frame"
    else:
        n = pc.novelty
        rule = f"novelty >= {n.threshold:g}, gap {n.min_gap}..{n.max_gap or 'inf'}"
    busy = "waits" if pc.when_busy == "wait" or not pc.background else "replaces"
    return f"{rule}, {'background' if pc.background else 'in line'}, {busy} when busy (max_pending {pc.max_pending})"


def _frames_text(frames: slice) -> str:
    def part(v: int | None) -> str:
        return "" if v is None else str(v)

    return f"{part(frames.start)}:{part(frames.stop)}:{part(frames.step)}"


def _loads() -> list[float]:
    return [round(float(v), 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else []


def _load() -> float:
    return float(os.getloadavg()[0]) if hasattr(os, "getloadavg") else float("nan")
