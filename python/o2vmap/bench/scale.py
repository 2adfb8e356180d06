"""Benchmark of the ways past one process (``o2vmap bench scale``): perception executors and many-scene runs.

Perception: the same frames perceived by the thread executor (one worker thread in this process), a pool of one
Ray actor and a pool of two, in one process, one after the other, with the same backends and settings (the ``cpu``
preset's unless named; one torch thread each). Each executor is started (models loaded) and warmed up on one frame
per worker before it is timed; ``fps`` is frames / wall time from the first submission to the last result, of the
best of ``--repeats`` passes (``pass_seconds`` has them all), and
``identical`` says whether every executor gave the thread executor's masks and features bit for bit. On a 2-core
machine the point is Ray's overhead, not a speed-up: the bar is the thread executor's frame rate within 1.3x of one
actor's (``thread_over_ray_1`` <= 1.3).

Many scenes: ``o2vmap eval`` of the same scenes (simulated, with ground truth; ``oracle`` features and ``gt`` masks)
serially in this process and as Ray tasks (one CPU each), with ``reports_identical`` comparing the reports without
their wall times. The Ray cluster is started once, before everything (its start is ``ray_start_s``, not counted in
either side), so both sides run with the same background processes.

Frames come from the 7-Scenes kitchen in ``$O2V_DATA`` (640x480, spread over the sequence) when it is there, else
from a simulated scene. The machine's load average before and after is part of the result (a shared machine's
figures depend on it).
"""

from __future__ import annotations

import functools
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BAR_RAY_1_OVER_THREAD = 1.3
"""Issue 19: the thread executor's frame rate within this factor of one Ray actor's."""


@dataclass
class ScaleOptions:
    """What ``o2vmap bench scale`` measures."""

    data: Path | None = None
    """Scene of the perception frames (any dataset ``o2vmap.load`` reads); None: the 7-Scenes kitchen in
    ``$O2V_DATA``, else a simulated scene."""
    frames: int = 8
    """Timed perception frames per executor and pass."""
    repeats: int = 2
    """Timed passes over the frames per executor; the best pass counts (the least disturbed by other load)."""
    segmenter: str | None = None
    """Segmenter backend (None: the ``cpu`` preset's, mobilesam)."""
    embedder: str | None = None
    """Embedder backend (None: the ``cpu`` preset's, conse)."""
    scenes: int = 2
    """Simulated scenes of the many-scene part (0: skip it)."""
    scene_frames: int = 60
    """Frames of each simulated scene."""
    scene_size: tuple[int, int] = (320, 240)
    """Size of the simulated scenes' frames."""
    ray_address: str | None = None
    """Ray cluster (None: start a local one)."""
    workdir: Path | None = None
    """Where the simulated scenes and reports go (None: a temporary folder, removed after)."""
    progress: Callable[[str], None] = field(default=lambda line: None)
    """Called with a line at each stage."""

    def check(self) -> None:
        """Refuse values out of range (ValueError naming the option)."""
        if self.frames < 1:
            raise ValueError(f"--frames: expected >= 1, got {self.frames}")
        if self.repeats < 1:
            raise ValueError(f"--repeats: expected >= 1, got {self.repeats}")
        if self.scenes < 0:
            raise ValueError(f"--scenes: expected >= 0, got {self.scenes}")
        if self.scene_frames < 1:
            raise ValueError(f"--scene-frames: expected >= 1, got {self.scene_frames}")
        if min(self.scene_size) < 8:
            raise ValueError(f"--scene-size: expected both sides >= 8, got {self.scene_size}")
        if self.data is not None and not Path(self.data).exists():
            raise FileNotFoundError(f"--data: not found: {self.data}")


def run_scale_bench(options: ScaleOptions) -> dict[str, Any]:
    """Run both parts; the result as plain JSON-able data (see the module docstring)."""
    from o2vmap.executors import ray_cluster

    options.check()
    say = options.progress
    result: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "load_average_before": _load()}}
    with tempfile.TemporaryDirectory(prefix="o2vmap-bench-scale-") as temporary:
        work = Path(options.workdir) if options.workdir is not None else Path(temporary)
        work.mkdir(parents=True, exist_ok=True)
        frames, source, classes = _perception_frames(options, work)
        scenes = _make_scenes(options, work) if options.scenes else []
        say(f"starting Ray ({options.ray_address or 'local cluster'})")
        start = time.perf_counter()
        connection = ray_cluster.acquire(options.ray_address)
        result["ray"] = {
            "start_s": time.perf_counter() - start,
            "started_local": connection.started_local,
            "address": connection.address,
        }
        try:
            result["perception"] = _perception_part(options, frames, source, classes, say)
            if scenes:
                result["scenes"] = _scenes_part(options, scenes, work, say)
        finally:
            ray_cluster.release()
    result["machine"]["load_average_after"] = _load()
    return result


# ---------------------------------------------------------------------------------------------------- perception


def _perception_frames(options: ScaleOptions, work: Path) -> tuple[list[Any], str, dict[int, str]]:
    """The frames to perceive, where they come from, and the class names of their ground truth (if any)."""
    from o2vmap.datasets import load

    root = options.data
    if root is None:
        kitchen = Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
        root = kitchen if kitchen.is_dir() else None
    if root is None:
        from o2vmap.datasets.sim import make_scene

        root = make_scene(
            work / "perception-scene", "tabletop", frames=max(options.frames + 2, 4), width=640, height=480
        )
    dataset = load(root)
    if len(dataset) == 0:
        raise ValueError(f"--data: {root} has no frames")
    count = options.frames + 2  # + warm-up frames (one per worker, at most two workers)
    positions = np.unique(np.linspace(0, len(dataset) - 1, count).round().astype(int))
    frames = [dataset[int(i)] for i in positions]
    while len(frames) < count:  # a short sequence: frames repeat
        frames.append(frames[len(frames) % len(positions)])
    gt = getattr(dataset, "ground_truth", None)
    classes = {int(i): str(o.get("class", "")) for i, o in gt.objects.items()} if gt else {}
    return frames, str(root), classes


def _perception_part(
    options: ScaleOptions, frames: list[Any], source: str, classes: dict[int, str], say: Callable[[str], None]
) -> dict[str, Any]:
    import torch

    from o2vmap.config import MapperConfig
    from o2vmap.executors import ThreadPerceptionExecutor
    from o2vmap.executors.ray_pool import RayPerceptionExecutor
    from o2vmap.perception.registry import build_embedder, build_segmenter
    from o2vmap.semantic.perceive import perceive

    config = MapperConfig.preset("cpu")
    pc = config.perception
    if options.segmenter:
        pc.segmenter = options.segmenter
    if options.embedder:
        pc.embedder = options.embedder
    config.validate()
    threads = int(config.num_threads) or 1
    torch.set_num_threads(threads)
    warm, timed = frames[:2], frames[2:]
    out: dict[str, Any] = {
        "frames": len(timed),
        "size": [timed[0].width, timed[0].height],
        "source": source,
        "segmenter": pc.segmenter,
        "embedder": pc.embedder,
        "torch_threads": threads,
    }
    observations: dict[str, list[Any]] = {}

    say("thread executor: loading the models")
    start = time.perf_counter()
    segmenter = build_segmenter(pc.segmenter, pc.segmenters)
    embedder = build_embedder(pc.embedder, pc.embedders)

    def local(frame: Any) -> Any:
        return perceive(
            frame.rgb,
            segmenter,
            embedder,
            instances=frame.instances,
            classes=classes,
            max_side=pc.max_side,
            min_mask_area=pc.min_mask_area,
        )

    thread = ThreadPerceptionExecutor(local, background=True)
    startup = time.perf_counter() - start
    out["thread"], observations["thread"] = _timed(thread, warm[:1], timed, options.repeats, startup, say, "thread")
    thread.shutdown()
    for actors in (1, 2):
        name = f"ray_{actors}"
        say(f"{actors} Ray actor(s): starting")
        pc.ray.actors = actors
        start = time.perf_counter()
        pool = RayPerceptionExecutor(pc, classes=classes, num_threads=threads)
        startup = time.perf_counter() - start
        try:
            out[name], observations[name] = _timed(pool, warm[:actors], timed, options.repeats, startup, say, name)
        finally:
            pool.shutdown()
    reference = observations["thread"]
    out["identical"] = all(
        _same_observation(a, b)
        for name in ("ray_1", "ray_2")
        for a, b in zip(reference, observations[name], strict=True)
    )
    thread_fps = out["thread"]["fps"]
    out["thread_over_ray_1"] = thread_fps / out["ray_1"]["fps"]
    out["ray_2_over_thread"] = out["ray_2"]["fps"] / thread_fps
    out["bar_ray_1_within"] = BAR_RAY_1_OVER_THREAD
    out["ray_1_within_bar"] = bool(out["thread_over_ray_1"] <= BAR_RAY_1_OVER_THREAD)
    return out


def _timed(
    executor: Any,
    warm: Sequence[Any],
    frames: Sequence[Any],
    repeats: int,
    startup: float,
    say: Callable[[str], None],
    name: str,
) -> tuple[dict[str, Any], list[Any]]:
    """Warm up on ``warm`` (all at once: one frame per worker), then time ``repeats`` passes over ``frames``."""
    for future in [executor.submit(f) for f in warm]:
        future.result()
    passes = []
    for r in range(repeats):
        say(f"{name}: timing {len(frames)} frames (pass {r + 1}/{repeats})")
        start = time.perf_counter()
        futures = [executor.submit(f) for f in frames]  # submit waits at the executor's in-flight limit
        observations = [f.result() for f in futures]
        passes.append(time.perf_counter() - start)
        if any(o is None for o in observations):
            raise RuntimeError(f"{name}: a frame was skipped (its Ray actor died)")
    seconds = min(passes)
    row = {
        "fps": len(frames) / seconds,
        "seconds": seconds,
        "pass_seconds": passes,
        "startup_s": startup,
        "segment_s_per_frame": float(np.mean([o.seconds_segment for o in observations])),
        "embed_s_per_frame": float(np.mean([o.seconds_embed for o in observations])),
        "masks_per_frame": float(np.mean([len(o.masks) for o in observations])),
        "retries": executor.counters.retries,
    }
    say(f"{name}: {row['fps']:.3f} frames/s")
    return row, observations


def _same_observation(a: Any, b: Any) -> bool:
    return bool(
        np.array_equal(a.masks.masks, b.masks.masks)
        and np.array_equal(a.masks.scores, b.masks.scores)
        and np.array_equal(a.features, b.features)
        and np.array_equal(a.confidence, b.confidence)
    )


# ---------------------------------------------------------------------------------------------------- scenes


def _make_scenes(options: ScaleOptions, work: Path) -> list[str]:
    from o2vmap.datasets.sim import make_scene
    from o2vmap.datasets.sim_scenes import SCENES

    names = sorted(SCENES)
    width, height = options.scene_size
    out = []
    for i in range(options.scenes):
        name = names[i % len(names)]
        root = work / "scenes" / f"{name}-{i}"
        if not (root / "poses.txt").is_file():
            make_scene(root, name, frames=options.scene_frames, width=width, height=height, seed=i, overwrite=True)
        out.append(str(root))
    return out


def _scenes_part(options: ScaleOptions, scenes: list[str], work: Path, say: Callable[[str], None]) -> dict[str, Any]:
    import json

    from o2vmap.eval.runner import EvalConfig
    from o2vmap.eval.scene_job import eval_task, without_timings
    from o2vmap.executors.scenes import SceneTask, run_scenes

    config = EvalConfig(embedder="oracle", segmenter="gt")
    job = functools.partial(eval_task, config)
    walls: dict[str, float] = {}
    reports: dict[str, list[Any]] = {}
    for side in ("serial", "ray"):
        folder = work / f"reports-{side}"
        tasks = [SceneTask(Path(s).name, s, str(folder / f"{Path(s).name}.json")) for s in scenes]
        for task in tasks:
            Path(task.out).unlink(missing_ok=True)
        say(f"{len(tasks)} scenes, {side}")
        start = time.perf_counter()
        outcomes = run_scenes(tasks, job, finished=lambda task: False, use_ray=side == "ray", ray_address=None)
        walls[side] = time.perf_counter() - start
        failed = [o for o in outcomes if o.status != "done"]
        if failed:
            raise RuntimeError(f"scenes ({side}): {failed[0].task.name} {failed[0].status}: {failed[0].error}")
        reports[side] = [without_timings(json.loads(Path(t.out).read_text())) for t in tasks]
        say(f"{side}: {walls[side]:.1f} s")
    return {
        "count": len(scenes),
        "frames_each": options.scene_frames,
        "size": list(options.scene_size),
        "serial_s": walls["serial"],
        "ray_s": walls["ray"],
        "ray_speedup": walls["serial"] / walls["ray"],
        "reports_identical": reports["serial"] == reports["ray"],
        "reports_differences": _differences(reports["serial"], reports["ray"])[:20],
    }


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Where two JSON values differ: ``path: a != b`` for each differing leaf (``[i]`` and ``.key`` steps)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b), key=str):
            if key not in a or key not in b:
                out.append(f"{path}.{key}: only in {'serial' if key in a else 'ray'}")
            else:
                out += _differences(a[key], b[key], f"{path}.{key}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path or '.'}: {a!r:.80} != {b!r:.80}"]


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else []
