"""Run several methods on the same frames with the same perception outputs and score them.

Methods: ``full`` (the O2V mapper), ``no-voting`` (last observation wins), ``no-split`` (never split), each a
:class:`~o2vmap.mapper.Mapper` with that ``ablation``, and ``2d`` (:class:`~o2vmap.eval.baseline2d.Baseline2D`,
per frame, no map). One :class:`~o2vmap.eval.cache.PerceptionCache` segments and encodes each frame once; every
method sees identical masks and features.

Settings: the 3D methods' :class:`~o2vmap.config.MapperConfig` is built like ``o2vmap map``'s (a preset, then a
config file, then ``--set`` overrides, :func:`o2vmap.io.config_file.build_config`); the perception backends are
chosen by name (:attr:`EvalConfig.segmenter`, :attr:`EvalConfig.embedder`) and take their settings from that
config (``perception.segmenters.<name>``, ``perception.embedders.<name>``); ``label_noise`` / ``feature_noise``
set the ``oracle`` embedder's per-frame mistakes (:mod:`o2vmap.perception.oracle`).

Protocol: every frame of the selected range is mapped (the mapper runs perception on its own schedule,
``semantic_every``); after the last frame, each method's relevance image of every query is rendered at every
``eval_every``-th frame of the range (the map is evaluated when complete; the 3D methods render with the frame's
measured depth), the 2D baseline segments and encodes those frames itself, the same decision rule
(:func:`~o2vmap.eval.baseline2d.decide`; by default ``classes``: argmax over the queries and the scene's other
ground-truth classes, thresholded against the canonical negatives) turns relevance into masks, and
:class:`~o2vmap.eval.metrics2d.QueryIoU` scores them. The 3D scores (:mod:`o2vmap.eval.metrics3d`) use each map's own leaves, with ground-truth votes from
every mapped frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.datasets import Frame, load
from o2vmap.eval.baseline2d import DEFAULT_RULE, DEFAULT_THRESHOLD, RULE_TEXT, RULES, Baseline2D, decide, other_classes
from o2vmap.eval.cache import CachedEmbedder, CachedSegmenter, PerceptionCache
from o2vmap.eval.metrics2d import Query, QueryIoU, query_targets, scene_queries
from o2vmap.eval.metrics3d import PROMPT_TEMPLATE, VoxelVotes, evaluate_voxels
from o2vmap.geometry import backproject_depth

logger = logging.getLogger(__name__)

METHODS: tuple[str, ...] = ("full", "2d", "no-voting", "no-split")
"""Method names: ``2d`` is the per-frame baseline, the others are Mapper ablations."""


@dataclass
class EvalConfig:
    """Settings of one evaluation run."""

    embedder: str = "oracle"
    """Embedder backend (:func:`o2vmap.perception.make_embedder` name)."""
    segmenter: str = "gt"
    """Segmenter backend (:func:`o2vmap.perception.make_segmenter` name)."""
    methods: tuple[str, ...] = METHODS
    """Methods to run, from :data:`METHODS`."""
    frames: slice = field(default_factory=lambda: slice(None))
    """Positions of the scene's frames that are mapped (``A:B:S``)."""
    eval_every: int = 1
    """Evaluate every ``eval_every``-th mapped frame (the first always)."""
    preset: str = "cpu"
    """``MapperConfig.preset`` name of the 3D methods."""
    semantic_every: int | None = None
    """Run perception in the mapper every n-th frame; the preset's value when None."""
    field_enabled: bool = False
    """Train the neural field while mapping (off: relevance is rendered with the measured depth, much faster)."""
    rule: str = DEFAULT_RULE
    """Pixel decision rule: :data:`o2vmap.eval.baseline2d.RULES` applied to every method's relevance images
    (default ``classes``: argmax over the queries and the scene's other classes, thresholded), or ``segment``: the
    3D methods answer with ``Mapper.segment`` (the mapper's own rule) and ``2d`` with ``threshold``."""
    threshold: float = DEFAULT_THRESHOLD
    """Relevance threshold of the decision rule."""
    with_3d: bool = True
    """Compute the voxel metrics of the 3D methods."""
    stride_3d: int = 2
    """Pixel stride of the ground-truth voxel votes."""
    segmenter_config: dict[str, Any] = field(default_factory=dict)
    """Settings of the segmenter backend replacing those of the mapper config (``perception.segmenters.<name>``)."""
    embedder_config: dict[str, Any] = field(default_factory=dict)
    """Settings of the embedder backend replacing those of the mapper config (``perception.embedders.<name>``)."""
    config_file: str | None = None
    """A (partial) MapperConfig file (.json, .toml, .yaml) applied over the preset, as ``o2vmap map --config``."""
    overrides: tuple[str, ...] = ()
    """``KEY=VALUE`` settings dotted from the MapperConfig root, applied last, as ``o2vmap map --set``."""
    label_noise: float | None = None
    """``oracle`` embedder: probability of a per-frame wrong-class feature per mask; None: as the config says."""
    feature_noise: float | None = None
    """``oracle`` embedder: std of the Gaussian noise on each unit feature; None: as the config says."""

    def __post_init__(self) -> None:
        """Check the settings (ValueError naming the field)."""
        if self.label_noise is not None and not 0.0 <= float(self.label_noise) <= 1.0:
            raise ValueError(f"label_noise must be in [0, 1], got {self.label_noise}")
        if self.feature_noise is not None and not float(self.feature_noise) >= 0.0:
            raise ValueError(f"feature_noise must be >= 0, got {self.feature_noise}")
        noisy = self.label_noise is not None or self.feature_noise is not None
        if noisy and self.embedder != "oracle":
            raise ValueError(f"label_noise / feature_noise apply to the oracle embedder only, not {self.embedder!r}")
        self.overrides = tuple(self.overrides)
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of {', '.join(METHODS)}, got {list(self.methods)}")
        if self.eval_every < 1:
            raise ValueError(f"eval_every must be >= 1, got {self.eval_every}")
        if self.rule not in (*RULES, "segment"):
            raise ValueError(f"rule must be one of {', '.join((*RULES, 'segment'))}, got {self.rule!r}")
        if self.stride_3d < 1:
            raise ValueError(f"stride_3d must be >= 1, got {self.stride_3d}")
        if self.semantic_every is not None and self.semantic_every < 1:
            raise ValueError(f"semantic_every must be >= 1, got {self.semantic_every}")


def parse_frames(text: str) -> slice:
    """Parse ``A:B:S`` (any part may be empty; ``A:B`` and ``A`` accepted) into a slice.

    Raises:
        ValueError: If a part is not an integer or the step is 0.
    """
    parts = text.split(":")
    if len(parts) > 3:
        raise ValueError(f"frames must be A:B:S, got {text!r}")
    try:
        values = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ValueError(f"frames must be A:B:S with integers, got {text!r}") from None
    if len(values) == 1:
        values = [values[0], None if values[0] is None else values[0] + 1]
    if len(values) == 3 and values[2] == 0:
        raise ValueError(f"frames step must not be 0, got {text!r}")
    return slice(*values)


def _frames_text(frames: slice) -> str:
    def part(v: int | None) -> str:
        return "" if v is None else str(v)

    return f"{part(frames.start)}:{part(frames.stop)}:{part(frames.step)}"


class _Scene:
    """The loaded frames, queries and ground truth of a scene."""

    def __init__(self, scene_dir: Path | str, frames: slice) -> None:
        dataset = load(scene_dir)
        gt = dataset.ground_truth
        if gt is None or not gt.objects:
            raise ValueError(f"scene_dir {scene_dir}: no ground truth (gt/objects.json) to evaluate against")
        self.root = Path(scene_dir)
        self.frames: list[Frame] = list(dataset[frames])
        if not self.frames:
            raise ValueError(f"frames {_frames_text(frames)} selects no frame of {len(dataset)} in {scene_dir}")
        if any(f.instances is None for f in self.frames):
            raise ValueError(f"scene_dir {scene_dir}: some selected frames have no gt/instances image")
        self.objects = {int(k): v for k, v in gt.objects.items()}
        self.classes = {k: str(v["class"]) for k, v in self.objects.items()}
        self.queries: list[Query] = scene_queries(gt.queries, self.objects)
        self.class_names = sorted(set(self.classes.values()))
        self.texts = [q.text for q in self.queries]
        self.other_classes = other_classes([(q.text, q.classes) for q in self.queries], self.class_names)
        """The scene's classes no query names (competitors of the ``classes`` rule)."""

    def candidates(self, rule: str) -> list[str]:
        """The texts whose relevance the rule compares: the queries, then (``classes`` rule) the other classes."""
        return self.texts + (self.other_classes if rule == "classes" else [])


def run_eval(
    scene_dir: Path | str,
    config: EvalConfig,
    *,
    segmenter: Any = None,
    embedder: Any = None,
    mapper_factory: Callable[..., Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Evaluate the configured methods on one scene.

    Args:
        scene_dir: An o2v scene folder with ``gt/``.
        config: The run's settings.
        segmenter: A ready segmenter (built from ``config.segmenter`` when None).
        embedder: A ready embedder (built from ``config.embedder`` when None).
        mapper_factory: ``(method, segmenter, embedder) -> mapper``; :func:`make_mapper` when None.
        progress: Called with a line of text at each stage.

    Returns:
        The report: ``{"methods": {name: {"mean_iou", "per_query", "miou3d", ...}}, "embedder", "segmenter",
        "frames", "seconds", ...}``.
    """
    from o2vmap.perception import make_embedder, make_segmenter

    say = progress or (lambda line: logger.info(line))
    start = time.perf_counter()
    scene = _Scene(scene_dir, config.frames)
    base_config = mapper_config(config)
    perception = base_config.perception
    seg_options = backend_options(perception, "segmenter", config.segmenter)
    emb_options = backend_options(perception, "embedder", config.embedder)
    segmenter = segmenter or make_segmenter(config.segmenter, **seg_options)
    embedder = embedder or make_embedder(config.embedder, **emb_options)
    cache = PerceptionCache(
        segmenter,
        embedder,
        scene.classes,
        max_side=perception.max_side,
        min_mask_area=perception.min_mask_area,
    )
    cache.register(scene.frames)
    eval_frames = scene.frames[:: config.eval_every]
    targets = [query_targets(f.instances, scene.objects, scene.queries) for f in eval_frames]
    rule = "threshold" if config.rule == "segment" else config.rule  # the 2d baseline's under ``segment``
    candidates = scene.candidates(rule)
    count = len(scene.texts)
    factory = mapper_factory or (lambda method, seg, emb: make_mapper(method, config, seg, emb, scene.classes))
    results: dict[str, Any] = {}
    for method in config.methods:
        method_start = time.perf_counter()
        score = QueryIoU(scene.texts)
        if method == "2d":
            say(f"{method}: segmenting {len(eval_frames)} frames")
            baseline = Baseline2D(CachedEmbedder(cache), candidates)
            for frame, target in zip(eval_frames, targets, strict=True):
                masks = cache.masks(frame)
                features, _ = cache.features(frame)
                score.add(baseline.predict(masks, features, rule, config.threshold, count), target)
            entry: dict[str, Any] = score.summary()
            entry["miou3d"] = None
        else:
            say(f"{method}: mapping {len(scene.frames)} frames")
            mapper = factory(method, CachedSegmenter(cache), CachedEmbedder(cache))
            map_start = time.perf_counter()
            for frame in scene.frames:
                mapper.add_frame(frame)
            _finish(mapper)
            map_seconds = time.perf_counter() - map_start
            say(f"{method}: rendering {len(scene.texts)} queries at {len(eval_frames)} frames")
            for frame, target in zip(eval_frames, targets, strict=True):
                if config.rule == "segment":
                    score.add(segment_queries(mapper, scene.texts, frame), target)
                else:
                    relevance = render_queries(mapper, candidates, frame)
                    score.add(decide(relevance, config.rule, config.threshold, count), target)
            entry = score.summary()
            entry["map_seconds"] = map_seconds
            entry["map_size"] = map_size(mapper)
            entry["miou3d"] = None
            if config.with_3d:
                scores3d = voxel_scores(mapper, scene, scene.frames, config.stride_3d)
                entry["miou3d"] = scores3d["miou"]
                entry["macc3d"] = scores3d["macc"]
                entry["fwiou3d"] = scores3d["fwiou"]
                entry["scores3d"] = scores3d
        entry["seconds"] = time.perf_counter() - method_start
        results[method] = entry
        say(f"{method}: mean IoU {_fmt(entry['mean_iou'])}, 3D mIoU {_fmt(entry['miou3d'])}")
    return {
        "scene": str(scene.root),
        "methods": results,
        "embedder": embedder.name,
        "embedder_simulated": bool(getattr(embedder, "simulated", False)),
        "segmenter": segmenter.name,
        "frames": _frames_text(config.frames),
        "mapped_frames": len(scene.frames),
        "evaluated_frames": len(eval_frames),
        "size": [scene.frames[0].width, scene.frames[0].height],
        "queries": [{"text": q.text, "classes": list(q.classes)} for q in scene.queries],
        "class_names": scene.class_names,
        "perception_noise": _noise_record(embedder),
        "protocol": {
            "iou": "pooled over evaluated frames: sum intersections / sum unions per query (o2vmap.eval.metrics2d)",
            "rule": config.rule,
            "rule_text": RULE_TEXT.get(config.rule, "the mapper's own Mapper.segment (3D methods); threshold (2d)"),
            "other_classes": scene.other_classes if rule == "classes" else [],
            "threshold": config.threshold,
            "eval_every": config.eval_every,
            "preset": config.preset,
            "config_file": config.config_file,
            "overrides": list(config.overrides),
            "semantic_every": base_config.semantic_every,
            "field_enabled": config.field_enabled,
            "prompt_template_3d": PROMPT_TEMPLATE,
            "stride_3d": config.stride_3d,
            "evaluated_after_mapping": True,
        },
        "segmenter_options": seg_options,
        "embedder_options": emb_options,
        "mapper_config": base_config.to_dict() if any(m != "2d" for m in config.methods) else None,
        "perception_seconds": cache.seconds,
        "perception_frames": cache.calls,
        "seconds": time.perf_counter() - start,
    }


def backend_options(perception: Any, kind: str, name: str, given: dict[str, Any] | None = None) -> dict[str, Any]:
    """Settings of a perception backend by name, from the mapper config, with ``given`` values replacing them.

    So ``--segmenter mobilesam`` with the ``cpu`` preset uses the preset's 8x8 point grid
    (``perception.segmenters.mobilesam``), and ``--set perception.embedders.oracle.label_noise=0.4`` reaches the
    oracle.

    Args:
        perception: The mapper config's :class:`~o2vmap.config.PerceptionConfig`.
        kind: ``"segmenter"`` or ``"embedder"``.
        name: The backend's name.
        given: Values replacing the config's (keyword arguments of ``make_segmenter`` / ``make_embedder``).

    Returns:
        Keyword arguments of ``make_segmenter(name, ...)`` / ``make_embedder(name, ...)``.

    Raises:
        ValueError: ``kind`` or ``name`` is unknown.
    """
    from dataclasses import asdict

    if kind == "segmenter":
        settings = perception.segmenters.of(name)
        out = {} if settings is None else asdict(settings)
    elif kind == "embedder":
        settings = perception.embedders.of(name)
        out = asdict(settings["conse"]) | asdict(settings["clip"]) if name == "auto" else asdict(settings)
    else:
        raise ValueError(f"kind: expected 'segmenter' or 'embedder', got {kind!r}")
    return out | dict(given or {})


def mapper_config(config: EvalConfig, method: str = "full") -> Any:
    """The ``MapperConfig`` of a 3D method, built as ``o2vmap map`` builds it.

    The preset, the config file and the ``--set`` overrides, then the run's backends, segmenter / embedder
    settings, noise, ``semantic_every`` and field setting.

    Args:
        config: The run's settings.
        method: ``full``, ``no-voting`` or ``no-split`` (the config's ``ablation``).

    Returns:
        The mapper config.

    Raises:
        ValueError: A bad preset, file, key or value (naming where it came from).
    """
    from o2vmap.config_schema import build
    from o2vmap.io.config_file import build_config

    base = build_config(config.preset, config.config_file, list(config.overrides))
    tree = base.to_dict()
    perception = tree["perception"]
    perception["segmenter"], perception["embedder"] = config.segmenter, config.embedder
    if config.segmenter_config and config.segmenter != "gt":
        perception["segmenters"][config.segmenter].update(config.segmenter_config)
    if config.embedder_config:
        for backend in ("clip", "conse") if config.embedder == "auto" else (config.embedder,):
            section = perception["embedders"][backend]
            section.update({k: v for k, v in config.embedder_config.items() if k in section})
    oracle = perception["embedders"]["oracle"]
    if config.label_noise is not None:
        oracle["label_noise"] = float(config.label_noise)
    if config.feature_noise is not None:
        oracle["feature_noise"] = float(config.feature_noise)
    tree["ablation"] = method
    if config.semantic_every is not None:
        tree["semantic_every"] = config.semantic_every
    tree["field"]["enabled"] = config.field_enabled
    # the protocol perceives every semantic_every-th frame (the frames the 2d baseline is scored on), whatever the
    # timing: not the preset's novelty schedule, unless --set / --config asks for another; and in line, so that
    # the map does not depend on when background perception finished (the order in which the field and the
    # integration allocate voxels numbers the nodes: a run's map file and heap bytes would vary with the load)
    named = {o.split("=", 1)[0].strip() for o in config.overrides}
    if "perception.schedule" not in named:
        perception["schedule"] = "every"
    if "perception.when_busy" not in named:
        perception["when_busy"] = "wait"
    if "perception.background" not in named:
        perception["background"] = False
    return build(type(base), tree)


def _noise_record(embedder: Any) -> dict[str, Any] | None:
    """The oracle's per-frame mistakes as set and as drawn (None for a real embedder)."""
    settings = getattr(embedder, "config", None)
    if getattr(embedder, "name", "") != "oracle" or settings is None:
        return None
    counts = dict(getattr(embedder, "counts", {}))
    masks = counts.get("masks", 0)
    return {
        "label_noise": float(settings.label_noise),
        "feature_noise": float(settings.feature_noise),
        "visibility_noise": float(settings.noise),
        "seed": int(settings.seed),
        "masks_encoded": int(masks),
        "masks_swapped": int(counts.get("swapped", 0)),
        "swap_rate": (counts.get("swapped", 0) / masks) if masks else None,
    }


def make_mapper(
    method: str, config: EvalConfig, segmenter: Any, embedder: Any, classes: dict[int, str] | None = None
) -> Any:
    """A Mapper for one of the 3D methods that takes the cached perception as it is.

    The preset's downscale (``perception.max_side``) and small-mask filter (``perception.min_mask_area``) are
    applied once by the runner's :class:`~o2vmap.eval.cache.PerceptionCache`, so the mapper gets both set to 0.

    Args:
        method: ``full``, ``no-voting`` or ``no-split``.
        config: The run's settings.
        segmenter: Segmenter handed to the mapper (a :class:`~o2vmap.eval.cache.CachedSegmenter`).
        embedder: Embedder handed to the mapper (a :class:`~o2vmap.eval.cache.CachedEmbedder`).
        classes: Ground-truth class per instance id (the ``oracle`` embedder needs them).

    Returns:
        The mapper.
    """
    from o2vmap.mapper import Mapper

    cfg = mapper_config(config, method)
    cfg.perception.max_side = 0
    cfg.perception.min_mask_area = 0.0
    return Mapper(cfg, segmenter=segmenter, embedder=embedder, classes=classes)


def map_size(mapper: Any) -> dict[str, int] | None:
    """What a 3D method's map holds: base voxels, leaves, instances and heap bytes (None for a stand-in).

    Returns:
        ``base_voxels``, ``leaves``, ``instances``, ``feature_bytes`` (stored language features) and
        ``total_bytes`` (the core map's heap), or None when the mapper exposes no core map.
    """
    core = getattr(mapper, "map", None)
    if core is None or not callable(getattr(core, "memory_bytes", None)):
        return None
    memory = core.memory_bytes()
    return {
        "base_voxels": int(core.num_base_voxels),
        "leaves": int(core.num_leaves),
        "instances": int(core.num_instances),
        "feature_bytes": int(memory["feature_bytes"]),
        "total_bytes": int(memory["total"]),
    }


def _finish(mapper: Any) -> None:
    """Wait for pending perception work, when the mapper runs it in the background."""
    for name in ("flush", "wait", "finish"):
        method = getattr(mapper, name, None)
        if callable(method):
            method()
            return


def render_queries(mapper: Any, texts: Sequence[str], frame: Frame) -> np.ndarray:
    """Relevance images ``(Q, H, W)`` of the queries from a mapper at a frame's pose, with its measured depth."""
    size = (frame.width, frame.height)
    images = [
        np.asarray(mapper.render_relevance(t, frame.pose, frame.intrinsics, size=size, depth=frame.depth))
        for t in texts
    ]
    out = np.stack(images).astype(np.float32) if images else np.zeros((0, frame.height, frame.width), np.float32)
    return np.nan_to_num(out, nan=0.0)


def segment_queries(mapper: Any, texts: Sequence[str], frame: Frame) -> np.ndarray:
    """Masks ``(Q, H, W)`` of the queries from the mapper's own ``segment`` rule, with the frame's depth."""
    size = (frame.width, frame.height)
    masks = [
        np.asarray(mapper.segment(t, frame.pose, frame.intrinsics, size=size, depth=frame.depth), dtype=bool)
        for t in texts
    ]
    return np.stack(masks) if masks else np.zeros((0, frame.height, frame.width), dtype=bool)


def leaf_lookup(mapper: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The function mapping world points to the mapper's leaf voxel ids (-1 outside).

    Raises:
        RuntimeError: If the mapper exposes no voxel map with ``leaf_of_points``.
    """
    for name in ("voxel_map", "map", "core", "_map", "_voxel_map"):
        candidate = getattr(mapper, name, None)
        if candidate is not None and callable(getattr(candidate, "leaf_of_points", None)):
            return candidate.leaf_of_points
    if callable(getattr(mapper, "leaf_of_points", None)):
        return mapper.leaf_of_points
    raise RuntimeError("the mapper exposes no voxel map with leaf_of_points (needed for the 3D metrics)")


def voxel_scores(mapper: Any, scene: _Scene, frames: Sequence[Frame], stride: int) -> dict[str, Any]:
    """3D metrics of a mapper's leaves (:func:`o2vmap.eval.metrics3d.evaluate_voxels`)."""
    lookup = leaf_lookup(mapper)
    index_of = {name: i for i, name in enumerate(scene.class_names)}
    top = max(scene.classes) + 1
    lut = np.full(top, -1, dtype=np.int64)
    for inst, name in scene.classes.items():
        if inst > 0:
            lut[inst] = index_of[name]
    votes = VoxelVotes(len(scene.class_names))
    for frame in frames:
        points, pixels = backproject_depth(frame.depth, frame.intrinsics.matrix(), frame.pose, stride=stride)
        inst = frame.instances.reshape(-1)[pixels].astype(np.int64)
        labels = np.where((inst > 0) & (inst < top), lut[np.clip(inst, 0, top - 1)], -1)
        votes.add(lookup(np.ascontiguousarray(points)), labels)

    def relevance_of(text: str) -> tuple[np.ndarray, np.ndarray]:
        leaf_ids, relevancy, _ = mapper.voxel_relevance(text)
        return np.asarray(leaf_ids), np.asarray(relevancy).reshape(-1)

    return evaluate_voxels(votes, relevance_of, scene.class_names, leaf_volume=leaf_volumes(mapper))


def leaf_volumes(mapper: Any) -> Callable[[np.ndarray], np.ndarray] | None:
    """Leaf ids -> relative volumes from the mapper's leaf snapshot; None when it has none (each leaf counts once).

    A leaf ``k`` splits finer than the largest weighs ``8 ** (K - k)`` (the finest leaf, ``K`` splits down, weighs
    1): exact integers, so the scores' sums do not depend on the order the leaves come in (m^3 in floating point
    would, in the last bits: a report would then depend on the core's thread count). The scores are ratios, so
    the unit does not matter.
    """
    snapshot = getattr(mapper, "leaf_snapshot", None)
    if not callable(snapshot):
        return None
    snap = snapshot()
    ids = np.asarray(snap.leaf_ids, dtype=np.int64)
    order = np.argsort(ids)
    ids, sizes = ids[order], np.asarray(snap.sizes, dtype=np.float64)[order]
    if sizes.size and not (np.all(np.isfinite(sizes)) and np.all(sizes > 0)):
        raise ValueError("leaf sizes must be finite and > 0")
    splits = np.round(np.log2(sizes.max() / sizes)) if sizes.size else sizes
    volumes = 8.0 ** (splits.max() - splits) if sizes.size else sizes

    def volume_of(leaves: np.ndarray) -> np.ndarray:
        leaves = np.asarray(leaves, dtype=np.int64)
        if ids.size == 0:
            return np.zeros(leaves.size)
        pos = np.clip(np.searchsorted(ids, leaves), 0, ids.size - 1)
        return np.where(ids[pos] == leaves, volumes[pos], 0.0)

    return volume_of


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"
