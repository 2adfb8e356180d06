"""The demo (``o2vmap demo --out DIR``): map the ``tabletop`` sim scene online, answer its queries, report.

Steps: render the scene into ``DIR/scene`` (an o2v folder with ground truth), map every frame with the ``cpu``
preset (MobileSAM 8x8 + ConSE unless overridden), then for each of the scene's queries: the top instances, the
pooled 2D IoU over every ``--eval-every``-th frame (prediction: the default decision rule of ``o2vmap eval``,
:data:`o2vmap.eval.baseline2d.DEFAULT_RULE`, on the relevance images rendered at the frame's pose with its
measured depth, the scene's other ground-truth classes such as floor and walls competing for the pixels; target:
the union of the ground-truth instances of the query's classes; IoU = sum of intersections / sum of unions, the
definition of :mod:`o2vmap.eval.metrics2d`), a summary image (RGB | relevance | ground truth, each panel at
least 320x240, :mod:`o2vmap.viz.summary_image`) at the evaluated frame that shows the query's objects most, and
a relevance PNG rendered from the neural field at the last frame's pose. Writes ``DIR/report.json``,
``DIR/report.md`` (a short account: which embedder ran and what that means, the figures, the files),
``DIR/summary/*.png``, ``DIR/relevance/*.png`` and ``DIR/mesh.ply``; ``progress`` gets one line per stage and per
frame. With ``--agent-base-url URL --agent-model M`` (any OpenAI-compatible endpoint), an agent then plans
``--agent-task`` over the map by the grounded tree search and ``DIR/agent/`` gets its transcript
(:mod:`o2vmap.agent.transcript`).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Sequence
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
    overrides: Sequence[str] = (),
    progress: Callable[[str], None] | None = None,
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
        semantic_every: Perceive every n-th frame (the every rule) instead of the preset's schedule, or None.
        eval_every: Evaluate the IoU on every N-th frame.
        render_size: Size ``(width, height)`` of the relevance PNGs, both >= 8.
        field: Train the neural field (False: semantic-only map, no mesh).
        agent: An :class:`~o2vmap.agent.planner.PlannerConfig` of an OpenAI-compatible endpoint: an agent then
            plans ``agent_task`` over the map by the grounded tree search and ``out/agent/`` gets its transcript
            (the report's ``agent`` entry); None: no agent.
        agent_task: The agent's task (default: a query object to the tray).
        overrides: ``KEY=VALUE`` settings dotted from the MapperConfig root, applied over the preset (as ``o2vmap
            map --set``; e.g. ``perception.embedders.clip.download=true``).
        progress: Called with one line per stage and per mapped frame (None: silent).

    Returns:
        The report.

    Raises:
        ValueError: A bad argument (the message names it).
    """
    import cv2

    from o2vmap.datasets import load
    from o2vmap.datasets.sim import make_scene
    from o2vmap.eval.baseline2d import DEFAULT_RULE, DEFAULT_THRESHOLD, RULE_TEXT, decide, other_classes
    from o2vmap.io.config_file import build_config
    from o2vmap.io.mesh_ply import write_mesh_ply
    from o2vmap.mapper import Mapper
    from o2vmap.viz.summary_image import summary_image

    say = progress or (lambda line: None)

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
        changes["perception.schedule"] = "every"  # the every-n-th rule instead of the preset's novelty rule
    changes["field.enabled"] = bool(field)
    config = _with_changes(build_config(preset, None, list(overrides)), changes)
    _check_weights(config)  # missing CLIP weights fail here, before the scene is rendered
    if agent is not None:
        agent.check()  # a bad endpoint config fails before the mapping, not after it
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    say(f"rendering the tabletop scene: {frames} frames at {width}x{height} into {out / 'scene'}")
    scene_dir = make_scene(out / "scene", "tabletop", frames, seed, width, height, overwrite=True)
    seconds_scene = time.perf_counter() - start
    dataset = load(scene_dir)
    gt = dataset.ground_truth
    objects = {int(i): o for i, o in gt.objects.items()}
    classes = {i: str(o["class"]) for i, o in objects.items()}

    say(f"loading the models: segmenter {config.perception.segmenter}, embedder {config.perception.embedder}")
    t0 = time.perf_counter()
    mapper = Mapper(config, classes=classes)
    seconds_models = time.perf_counter() - t0
    note = _note(mapper.summary(), mapper.embedder)
    say(f"embedder {getattr(mapper.embedder, 'name', '?')}: {note}")

    per_frame = []
    eval_frames = []
    t_map = time.perf_counter()
    for i, frame in enumerate(dataset):
        stats = mapper.add_frame(frame)
        per_frame.append(
            {k: stats[k] for k in ("frame", "semantic", "masks", "splits", "votes", "instances") if k in stats}
            | {"seconds": {k: round(v, 4) for k, v in stats["seconds"].items()}}
        )
        if i % eval_every == 0 or i == len(dataset) - 1:
            eval_frames.append(frame)
        rate = (i + 1) / max(time.perf_counter() - t_map, 1e-9)
        semantic = ", perception" if stats.get("semantic") else ""
        say(f"mapping frame {i + 1}/{len(dataset)} ({rate:.2f} frames/s{semantic}), {stats.get('leaves', '?')} leaves")
    say("waiting for the last perception results")
    mapper.flush()  # background perception: integrate the last frames (the wait counts in the fps)
    summary = mapper.summary()

    queries = gt.queries or [{"text": c, "classes": [c]} for c in sorted(set(classes.values()))]
    texts = [str(q["text"]) for q in queries]
    query_classes = [[str(c) for c in q["classes"]] for q in queries]
    others = other_classes(list(zip(texts, query_classes, strict=True)), sorted(set(classes.values())))
    candidates = texts + others
    (out / "relevance").mkdir(exist_ok=True)
    (out / "summary").mkdir(exist_ok=True)
    last = eval_frames[-1]
    intr = last.intrinsics.resized(rw, rh)
    ids_of = [np.array([i for i, c in classes.items() if c in qc], dtype=np.int64) for qc in query_classes]
    counts = np.zeros((len(texts), 2), dtype=np.int64)  # pooled intersections, unions
    best_view: list[tuple[int, int, Any]] = [(-1, -1, None)] * len(texts)  # (target pixels, frame position, view)
    t1 = time.perf_counter()
    say(f"answering {len(texts)} queries at {len(eval_frames)} frames (rule {DEFAULT_RULE})")
    for position, frame in enumerate(eval_frames):
        relevance = np.stack(
            [
                np.nan_to_num(np.asarray(mapper.render_relevance(c, frame.pose, frame.intrinsics, depth=frame.depth)))
                for c in candidates
            ]
        )
        predicted = decide(relevance, DEFAULT_RULE, DEFAULT_THRESHOLD, len(texts))
        for k, ids in enumerate(ids_of):
            target = np.isin(frame.instances, ids) if frame.instances is not None else np.zeros_like(predicted[k])
            counts[k] += _pooled_iou(predicted[k], target)
            if int(target.sum()) > best_view[k][0]:
                best_view[k] = (int(target.sum()), position, (frame, relevance[k], predicted[k], target))
    per_query: dict[str, Any] = {}
    for k, (text, qclasses, ids) in enumerate(zip(texts, query_classes, ids_of, strict=True)):
        inter, union = (int(v) for v in counts[k])
        iou = None if union == 0 else inter / union
        field_relevance = mapper.render_relevance(text, last.pose, intr, size=(rw, rh))
        png = out / "relevance" / f"{_slug(text)}.png"
        cv2.imwrite(str(png), _colorize(field_relevance, last.rgb))
        frame, relevance, predicted, target = best_view[k][2]
        caption = f"{text}: IoU {'n/a' if iou is None else f'{iou:.3f}'} over {len(eval_frames)} frames; frame "
        caption += f"{frame.index}; rule {DEFAULT_RULE}"
        image = summary_image(frame.rgb, relevance, predicted, target, text, caption)
        summary_png = out / "summary" / f"{_slug(text)}.png"
        cv2.imwrite(str(summary_png), image)
        true_centers = [
            ((np.asarray(objects[i]["aabb_min"]) + np.asarray(objects[i]["aabb_max"])) / 2).tolist()
            for i in ids
            if "aabb_min" in objects[i]
        ]
        per_query[text] = {
            "classes": qclasses,
            "iou": iou,
            "hits": [h.to_json() for h in mapper.query(text, top_k=3)],
            "true_aabb_centers": true_centers,
            "relevance_png": str(png.relative_to(out)),
            "summary_png": str(summary_png.relative_to(out)),
            "summary_frame": int(frame.index),
        }
    seconds_queries = time.perf_counter() - t1

    mesh_info: dict[str, Any] = {"written": False}
    if mapper.trainer is not None:
        say("extracting the mesh")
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
        "note": note,
        "fps": summary["fps"],
        "mapping": summary,
        "per_query_iou": {k: v["iou"] for k, v in per_query.items()},
        "mean_iou": float(np.mean(defined)) if defined else None,
        "iou_frames": [int(f.index) for f in eval_frames],
        "rule": {
            "name": DEFAULT_RULE,
            "text": RULE_TEXT[DEFAULT_RULE],
            "threshold": DEFAULT_THRESHOLD,
            "other_classes": others,
            "depth": "each evaluated frame's measured depth",
        },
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
    (out / "report.md").write_text(markdown_report(report))
    say(f"wrote {out / 'report.json'}, {out / 'report.md'} and {len(per_query)} summary images in {out / 'summary'}")
    return report


def _check_weights(config: Any) -> None:
    """Fail at once when the chosen CLIP backend has no weights (the message names the opt-in download switch)."""
    if config.perception.embedder == "clip":
        from o2vmap.perception.clip import require_clip_weights

        require_clip_weights(config.perception.embedders.clip)


def _note(summary: dict[str, Any], embedder: Any = None) -> str:
    """What the embedder that ran means for the figures, in plain words."""
    name = summary["embedder"]
    if summary["simulated_features"]:
        return (
            "Language features are SIMULATED from ground truth (oracle embedder): the figures measure the map and "
            "its fusion, not perception."
        )
    if name == "conse":
        return (
            "Language features are ConSE (an ImageNet classifier's scores projected into MiniLM sentence space), "
            "not CLIP: it knows ImageNet's object names only, so expect low IoU. For CLIP: --embedder clip with "
            "local open_clip weights, or add --set perception.embedders.clip.download=true to fetch them."
        )
    if name == "clip":
        weights = getattr(embedder, "weights", "open_clip weights")
        if getattr(embedder, "random_weights", False):
            return "CLIP with RANDOM weights (plumbing test only): the figures mean nothing."
        model = getattr(getattr(embedder, "config", None), "model_name", "open_clip")
        return f"Language features are CLIP ({model}, {weights}), as in the paper."
    return f"Language features from the {name} embedder."


def markdown_report(report: dict[str, Any]) -> str:
    """A short markdown account of a demo report: what ran, what it means, the figures and the files.

    Args:
        report: The dict :func:`run_demo` returns.

    Returns:
        The markdown text (written to ``report.md`` beside ``report.json``).
    """
    scene, mapping = report["scene"], report["mapping"]
    lines = [
        f"# o2vmap demo: {scene['name']} ({scene['frames']} frames, {scene['size'][0]}x{scene['size'][1]})",
        "",
        f"**Embedder: {report['embedder']}.** {report['note']}",
        "",
        f"Segmenter: {report['segmenter']}; preset {report['preset']}. Mapped {mapping['frames']} frames "
        f"({mapping['semantic_frames']} with perception) at {report['fps']:.2f} frames/s: "
        f"{mapping['leaves']} leaf voxels, {mapping['instances']} instances. Total {report['seconds']['total']:.1f} s.",
        "",
        f"Decision rule ({report['rule']['name']}): {report['rule']['text']}; threshold "
        f"{report['rule']['threshold']:g}; competing classes no query names: "
        f"{', '.join(report['rule']['other_classes']) or 'none'}. IoU pooled over frames "
        f"{', '.join(str(i) for i in report['iou_frames'])}.",
        "",
        "| query | IoU | top instance: relevancy, distance to the object | summary image |",
        "|---|---|---|---|",
    ]
    for text, entry in report["queries"].items():
        iou = "n/a" if entry["iou"] is None else f"{entry['iou']:.3f}"
        top = "none"
        if entry["hits"]:
            hit = entry["hits"][0]
            centers = np.asarray(entry["true_aabb_centers"], dtype=np.float64).reshape(-1, 3)
            where = ""
            if len(centers):
                distance = float(np.min(np.linalg.norm(centers - np.asarray(hit["centroid"]), axis=1)))
                where = f", {distance:.2f} m"
            top = f"{hit['relevancy']:.2f}{where}"
        lines.append(f"| {text} | {iou} | {top} | [{entry['summary_png']}]({entry['summary_png']}) |")
    mean = report["mean_iou"]
    lines += [
        "",
        f"Mean IoU: {'n/a' if mean is None else f'{mean:.3f}'}.",
        "",
        "Files: `report.json` (every figure and the config), `summary/` (RGB | relevance | ground truth per query), "
        "`relevance/` (relevance rendered from the map at the last pose), "
        + ("`mesh.ply` (the field's mesh), " if report["mesh"]["written"] else "")
        + "`scene/` (the rendered frames and their ground truth).",
        "",
    ]
    return "\n".join(lines)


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
