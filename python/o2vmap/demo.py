"""The demo (``o2vmap demo --out DIR``): map the ``tabletop`` sim scene online, answer its queries, report.

Steps: render the scene into ``DIR/scene`` (an o2v folder with ground truth), map every frame with the ``cpu``
preset (MobileSAM 8x8 + ConSE unless overridden), then for each of the scene's queries: the top instances, the
pooled 2D IoU over every ``--eval-every``-th frame (prediction: :meth:`Mapper.segment` at the frame's pose with
its measured depth; target: the union of the ground-truth instances of the query's classes; IoU = sum of
intersections / sum of unions, the definition of :mod:`o2vmap.eval.metrics2d`), and a relevance PNG rendered
from the neural field at the last frame's pose. Writes ``DIR/report.json``, ``DIR/relevance/*.png`` and
``DIR/mesh.ply``. With ``--agent-base-url URL --agent-model M`` (any OpenAI-compatible endpoint), an agent then plans
``--agent-task`` over the map by the grounded tree search and ``DIR/agent/`` gets its transcript
(:mod:`o2vmap.agent.transcript`).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np


def _pooled_iou(pred: np.ndarray, target: np.ndarray) -> tuple[int, int]:
    try:
        from o2vmap.eval.metrics2d import intersection_union
    except ImportError:  # the eval package is optional here
        return int((pred & target).sum()), int((pred | target).sum())
    inter, union = intersection_union(pred, target)
    return int(inter), int(union)


def _colorize(relevance: np.ndarray, rgb: np.ndarray | None) -> np.ndarray:
    import cv2

    heat = cv2.applyColorMap(np.clip(relevance * 255.0, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    if rgb is None:
        return heat
    base = cv2.resize(np.ascontiguousarray(rgb[..., ::-1]), (heat.shape[1], heat.shape[0]))
    return cv2.addWeighted(base, 0.4, heat, 0.6, 0.0)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "query"


def run_demo(
    out: str | Path,
    *,
    frames: int = 40,
    size: tuple[int, int] = (320, 240),
    seed: int = 0,
    preset: str = "cpu",
    segmenter: str | None = None,
    embedder: str | None = None,
    semantic_every: int | None = None,
    eval_every: int = 5,
    render_size: tuple[int, int] = (160, 120),
    field: bool = True,
    agent: Any = None,
    agent_task: str | None = None,
) -> dict[str, Any]:
    """Run the demo and return the report (also written to ``out/report.json``).

    Args:
        out: Output folder (created; reused if present).
        frames: Frames of the camera path.
        size: Image size ``(width, height)``, both >= 8.
        seed: Scene seed (placement, path phase).
        preset: ``MapperConfig`` preset (``cpu`` or ``paper``).
        segmenter: Segmenter replacing the preset's (its settings stay as the preset has them), or None.
        embedder: Embedder replacing the preset's, or None.
        semantic_every: Replaces the preset's ``semantic_every``, or None.
        eval_every: Evaluate the IoU on every N-th frame.
        render_size: Size ``(width, height)`` of the relevance PNGs, both >= 8.
        field: Train the neural field (False: semantic-only map, no mesh).
        agent: An :class:`~o2vmap.agent.planner.PlannerConfig` of an OpenAI-compatible endpoint: an agent then
            plans ``agent_task`` over the map by the grounded tree search and ``out/agent/`` gets its transcript
            (the report's ``agent`` entry); None: no agent.
        agent_task: The agent's task (default: a query object to the tray).

    Returns:
        The report.

    Raises:
        ValueError: A bad argument (the message names it).
    """
    import cv2

    from o2vmap.config import MapperConfig
    from o2vmap.datasets import load
    from o2vmap.datasets.sim import make_scene
    from o2vmap.io.mesh_ply import write_mesh_ply
    from o2vmap.mapper import Mapper

    width, height = _check_size(size, "size")
    rw, rh = _check_size(render_size, "render_size")
    if frames < 1:
        raise ValueError(f"frames: expected >= 1, got {frames}")
    if eval_every < 1:
        raise ValueError(f"eval_every: expected >= 1, got {eval_every}")
    changes: dict[str, Any] = {}
    if segmenter is not None:
        changes["perception.segmenter"] = segmenter
    if embedder is not None:
        changes["perception.embedder"] = embedder
    if semantic_every is not None:
        changes["semantic_every"] = semantic_every
    changes["field.enabled"] = bool(field)
    config = _with_changes(MapperConfig.preset(preset), changes)
    if agent is not None:
        agent.check()  # a bad endpoint config fails before the mapping, not after it
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    scene_dir = make_scene(out / "scene", "tabletop", frames, seed, width, height, overwrite=True)
    seconds_scene = time.perf_counter() - start
    dataset = load(scene_dir)
    gt = dataset.ground_truth
    objects = {int(i): o for i, o in gt.objects.items()}
    classes = {i: str(o["class"]) for i, o in objects.items()}

    t0 = time.perf_counter()
    mapper = Mapper(config, classes=classes)
    seconds_models = time.perf_counter() - t0

    per_frame = []
    eval_frames = []
    for i, frame in enumerate(dataset):
        stats = mapper.add_frame(frame)
        per_frame.append(
            {k: stats[k] for k in ("frame", "semantic", "masks", "splits", "votes", "instances") if k in stats}
            | {"seconds": {k: round(v, 4) for k, v in stats["seconds"].items()}}
        )
        if i % eval_every == 0 or i == len(dataset) - 1:
            eval_frames.append(frame)
    mapper.flush()  # background perception: integrate the last frames (the wait counts in the fps)
    summary = mapper.summary()

    queries = gt.queries or [{"text": c, "classes": [c]} for c in sorted(set(classes.values()))]
    (out / "relevance").mkdir(exist_ok=True)
    last = eval_frames[-1]
    intr = last.intrinsics.resized(rw, rh)
    per_query: dict[str, Any] = {}
    t1 = time.perf_counter()
    for q in queries:
        text, qclasses = str(q["text"]), [str(c) for c in q["classes"]]
        ids = np.array([i for i, c in classes.items() if c in qclasses], dtype=np.int64)
        inter = union = 0
        for frame in eval_frames:
            pred = mapper.segment(text, frame.pose, frame.intrinsics, depth=frame.depth)
            target = np.isin(frame.instances, ids) if frame.instances is not None else np.zeros_like(pred)
            a, b = _pooled_iou(pred, target)
            inter, union = inter + a, union + b
        relevance = mapper.render_relevance(text, last.pose, intr, size=(rw, rh))
        png = out / "relevance" / f"{_slug(text)}.png"
        cv2.imwrite(str(png), _colorize(relevance, last.rgb))
        true_centers = [
            ((np.asarray(objects[i]["aabb_min"]) + np.asarray(objects[i]["aabb_max"])) / 2).tolist()
            for i in ids
            if "aabb_min" in objects[i]
        ]
        per_query[text] = {
            "classes": qclasses,
            "iou": None if union == 0 else inter / union,
            "hits": [h.to_json() for h in mapper.query(text, top_k=3)],
            "true_aabb_centers": true_centers,
            "relevance_png": str(png.relative_to(out)),
        }
    seconds_queries = time.perf_counter() - t1

    mesh_info: dict[str, Any] = {"written": False}
    if mapper.trainer is not None:
        t2 = time.perf_counter()
        mesh = mapper.mesh()
        write_mesh_ply(out / "mesh.ply", mesh)
        mesh_info = {
            "written": True,
            "path": "mesh.ply",
            "vertices": int(mesh.vertices.shape[0]),
            "faces": int(mesh.faces.shape[0]),
            "seconds": time.perf_counter() - t2,
        }

    defined = [v["iou"] for v in per_query.values() if v["iou"] is not None]
    report = {
        "scene": {"name": "tabletop", "frames": frames, "size": [width, height], "seed": seed},
        "preset": preset,
        "segmenter": summary["segmenter"],
        "embedder": summary["embedder"],
        "simulated_features": summary["simulated_features"],
        "note": _note(summary),
        "fps": summary["fps"],
        "mapping": summary,
        "per_query_iou": {k: v["iou"] for k, v in per_query.items()},
        "mean_iou": float(np.mean(defined)) if defined else None,
        "iou_frames": [int(f.index) for f in eval_frames],
        "queries": per_query,
        "instances": mapper.instances(),
        "mesh": mesh_info,
        "seconds": {
            "scene": seconds_scene,
            "models": seconds_models,
            "mapping": summary["seconds"].get("total", 0.0),
            "queries": seconds_queries,
            "total": time.perf_counter() - start,
        },
        "per_frame": per_frame,
        "config": config.to_dict(),
    }
    if agent is not None:
        from o2vmap.agent.transcript import default_task, run_agent_session

        task = agent_task or default_task([str(q["text"]) for q in queries])
        report["agent"] = run_agent_session(mapper, dataset, out, agent, task)
    tmp = out / "report.json.tmp"
    tmp.write_text(json.dumps(report, indent=2, default=_json_default))
    tmp.replace(out / "report.json")
    return report


def _note(summary: dict[str, Any]) -> str:
    if summary["simulated_features"]:
        return "Language features are SIMULATED from ground truth (oracle embedder); not a perception result."
    if summary["embedder"] == "conse":
        return "Language features are ConSE (ImageNet classifier projected into MiniLM sentence space), not CLIP."
    return ""


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _check_size(size: Any, name: str) -> tuple[int, int]:
    """``(width, height)`` with both integers >= 8, or ValueError naming ``name``."""
    try:
        width, height = (int(v) for v in size)
        ok = all(int(v) == v for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (width, height), got {size!r}") from None
    if not ok or width < 8 or height < 8:
        raise ValueError(f"{name}: expected (width, height) with both >= 8, got {size!r}")
    return width, height


def _with_changes(config: Any, changes: dict[str, Any]) -> Any:
    """``config`` with dotted settings replaced, checked (ValueError naming the key)."""
    from o2vmap.config_schema import build

    tree = config.to_dict()
    for dotted, value in changes.items():
        node = tree
        *parents, last = dotted.split(".")
        for name in parents:
            node = node[name]
        node[last] = value
    return build(type(config), tree)
