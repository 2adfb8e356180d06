"""The map as agent tools: plain methods over a loaded mapper that return JSON-able dicts (no MCP in here).

:class:`MapTools` wraps one mapper (loaded once, e.g. from a run folder) and answers ``list_objects``,
``query_objects``, ``locate``, ``render_view``, ``map_info`` and ``annotations``. A lock serialises the calls, so a
server may run them from several threads. Queries see the instances' annotations (what the agent learned by looking,
:mod:`o2vmap.agent.refine`; kept in the run folder, :mod:`o2vmap.io.annotations`) through the fusion rule of
:mod:`o2vmap.semantic.annotations`: each answer says whether the instance's feature or one of its annotations
``matched``. Bad arguments raise :class:`~o2vmap.agent.arguments.ToolArgumentError` (a
``ValueError``) whose message starts with the argument's name.

Confidence (``locate``, ``query_objects``): from the LERF relevancy ``r`` of an instance's fused feature to the
query against the canonical negatives (``r = min_n softmax(10 * [cos(f, q), cos(f, n)])[0]``, 0.5 = no better than
the closest negative phrase), ``confidence = clip(2 * (r - 0.5), 0, 1)``: 0 when the instance is no better than
"object" / "things" / "stuff" / "texture", 1 when it matches the query infinitely better. An instance is *found*
when ``r > FOUND_RELEVANCY``. The oracle embedder of the simulator gives relevancies near 1 for present classes;
CLIP features give smaller margins (LERF reports relevancies a little above 0.5 for present objects, so expect low
confidences; not measured here, where no CLIP weights are available).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.agent.arguments import MAX_TOP_K, ToolArgumentError, check_int, check_size, check_text
from o2vmap.agent.memory import AnnotationMemory
from o2vmap.agent.viewpoint import object_view_pose
from o2vmap.geometry import Intrinsics, check_pose, view_intrinsics

_LOG = logging.getLogger(__name__)

FOUND_RELEVANCY = 0.5
"""An instance answers a query (``found``) when its relevancy is above this (0.5 = no better than a negative)."""
DEFAULT_CAMERA = Intrinsics(320, 240, 277.13, 277.13, 159.5, 119.5)
"""Camera used for views of a run that records no intrinsics (320x240, 60 degrees horizontal field of view)."""


def relevancy_confidence(relevancy: float) -> float:
    """Confidence in ``[0, 1]`` of a LERF relevancy: ``clip(2 * (relevancy - 0.5), 0, 1)``, 6 decimals (0 for NaN)."""
    if not math.isfinite(relevancy):
        return 0.0
    return round(min(1.0, max(0.0, 2.0 * (float(relevancy) - 0.5))), 6)


@dataclass(frozen=True)
class RenderedView:
    """A rendered view: the PNG and what was rendered."""

    png: bytes
    """8-bit RGB PNG file contents."""
    info: dict[str, Any]
    """``mode`` (``color`` / ``relevance``), ``width``, ``height``, ``pose`` (4x4 camera-to-world, OpenCV),
    ``object_id``, ``query``, ``reference_frame`` (recorded camera whose direction an object view used)."""


class MapTools:
    """Agent tools over one mapper. Thread-safe (one call at a time).

    Example:
        >>> tools = MapTools.from_run("runs/tabletop")  # doctest: +SKIP
        >>> tools.locate("teddy bear")["position"]  # doctest: +SKIP
        [-0.26, 0.03, 0.87]
    """

    def __init__(
        self,
        mapper: Any,
        *,
        intrinsics: Intrinsics | None = None,
        camera_poses: np.ndarray | None = None,
        camera_frames: np.ndarray | None = None,
        run_info: Any = None,
        annotations: AnnotationMemory | None = None,
    ) -> None:
        """Wrap a mapper.

        Args:
            mapper: A :class:`~o2vmap.mapper.Mapper` (mapping may have ended; it is only queried).
            intrinsics: Camera of rendered views (default: :data:`DEFAULT_CAMERA`).
            camera_poses: ``(N, 4, 4)`` recorded camera-to-world poses (object views look from their direction).
            camera_frames: ``(N,)`` source frame numbers of ``camera_poses`` (object views then prefer the cameras
                of the frames the object was seen in); None when unknown.
            run_info: The run folder's :class:`~o2vmap.io.run_folder.RunInfo`, reported by :meth:`map_info`.
            annotations: The instances' annotations (default: none yet, kept in memory only).

        Raises:
            ValueError: ``camera_frames`` without ``camera_poses`` or of another length.
        """
        self.mapper = mapper
        self.intrinsics = intrinsics or DEFAULT_CAMERA
        self.camera_poses = None if camera_poses is None else np.asarray(camera_poses, np.float64).reshape(-1, 4, 4)
        self.camera_frames = None if camera_frames is None else np.asarray(camera_frames, np.int64).reshape(-1)
        if self.camera_frames is not None and (
            self.camera_poses is None or len(self.camera_frames) != len(self.camera_poses)
        ):
            count = 0 if self.camera_poses is None else len(self.camera_poses)
            raise ValueError(
                f"camera_frames: expected one frame number per camera pose ({count}), got {len(self.camera_frames)}"
            )
        self.run_info = run_info
        self.memory = annotations if annotations is not None else AnnotationMemory(mapper)
        self._lock = threading.Lock()

    @classmethod
    def from_run(cls, run_dir: str | os.PathLike[str]) -> MapTools:
        """Load a run folder once (no segmentation model is built) with its camera and recorded poses.

        Recorded poses are those of the frames the run has mapped (:func:`o2vmap.io.run_access.run_poses`: the
        dataset's frame selection, cut at the run's position) when the dataset is still where it was, else the
        field's keyframe window (logged), else none. The run's annotations are loaded too (an unusable annotations
        file is logged and left out: :class:`~o2vmap.agent.memory.AnnotationMemory`).

        Raises:
            o2vmap.io.run_folder.RunFolderError: A missing, corrupt or other-version run folder.
        """
        from o2vmap.io.run_access import load_run_for_queries

        mapper, info = load_run_for_queries(Path(run_dir))
        camera = info.run.get("intrinsics")
        intrinsics = (
            Intrinsics(**{k: camera[k] for k in ("width", "height", "fx", "fy", "cx", "cy")}) if camera else None
        )
        poses, frames = _recorded_poses(mapper, info)
        memory = AnnotationMemory.from_run(mapper, run_dir)
        return cls(
            mapper, intrinsics=intrinsics, camera_poses=poses, camera_frames=frames, run_info=info, annotations=memory
        )

    # ------------------------------------------------------------------ tools

    def list_objects(self) -> dict[str, Any]:
        """All instances of the retrieval map.

        Returns:
            ``{"count", "objects": [...]}``; each object has ``id``, ``centroid``, ``extent_min``, ``extent_max``,
            ``size`` (box side lengths, meters), ``point_count``, ``observations`` (mask observations merged into
            it), ``first_frame`` and ``last_frame`` (frames it was seen in first and last).
        """
        with self._lock:
            objects = [_object_json(item) for item in self.mapper.instances()]
        return {"count": len(objects), "objects": objects}

    def query_objects(self, text: object, top_k: object = 5) -> dict[str, Any]:
        """Instances that best match a text, best first.

        The ranking is the cosine of the instance feature with the text's, fused with the instances' annotations
        (:mod:`o2vmap.semantic.annotations`).

        Args:
            text: The query, e.g. ``"teddy bear"``.
            top_k: Number of instances, 1 to :data:`~o2vmap.agent.arguments.MAX_TOP_K`.

        Returns:
            ``{"query", "count", "results": [...]}``; each result has ``rank``, ``id``, ``score`` (cosine of the
            instance feature), ``relevancy`` (fused), ``confidence``, ``found``, ``matched`` (``"instance"`` or
            ``"annotation"``), ``annotation`` (the matching annotation's text, else None), ``instance_relevancy``,
            ``centroid``, ``extent_min``, ``extent_max``, ``size``, ``point_count``; plus ``message`` when the map
            has no instance.

        Raises:
            ToolArgumentError: Empty ``text`` or ``top_k`` out of range.
        """
        query = check_text(text, "text")
        k = check_int(top_k, "top_k", 1, MAX_TOP_K)
        with self._lock:
            fused = self.memory.query(query, top_k=k)
            counts = {item["id"]: item["point_count"] for item in self.mapper.instances()} if fused else {}
        results = []
        for rank, answer in enumerate(fused):
            hit = answer.hit
            relevancy = _finite(answer.relevancy)
            results.append(
                {
                    "rank": rank + 1,
                    "id": int(hit.id),
                    "score": _finite(hit.score),
                    "relevancy": relevancy,
                    "confidence": relevancy_confidence(answer.relevancy),
                    "found": bool(answer.relevancy > FOUND_RELEVANCY),
                    "matched": answer.matched,
                    "annotation": answer.annotation if answer.matched == "annotation" else None,
                    "instance_relevancy": _finite(hit.relevancy),
                    "centroid": _floats(hit.centroid),
                    "extent_min": _floats(hit.extent_min),
                    "extent_max": _floats(hit.extent_max),
                    "size": _floats(np.asarray(hit.extent_max) - np.asarray(hit.extent_min)),
                    "point_count": counts.get(int(hit.id)),
                }
            )
        out: dict[str, Any] = {"query": query, "count": len(results), "results": results}
        if not results:
            out["message"] = "the map has no instance yet"
        return out

    def locate(self, text: object) -> dict[str, Any]:
        """The best 3D position of a text in the map, with a confidence.

        The position is the centroid of the best-ranked instance (annotations count: see :meth:`query_objects`);
        ``confidence`` is
        :func:`relevancy_confidence` of its relevancy (see the module docstring); ``found`` is False (with a
        ``message`` saying "not found") when the map has no instance or the best one is no better than the
        canonical negatives; ``position`` is then the best guess (None without instances).

        Args:
            text: The query.

        Returns:
            ``{"query", "found", "position", "confidence", "relevancy", "object_id", "extent_min", "extent_max",
            "matched", "annotation", "message"}``.

        Raises:
            ToolArgumentError: Empty ``text``.
        """
        query = check_text(text, "text")
        with self._lock:
            fused = self.memory.query(query, top_k=1)
        if not fused:
            return {
                "query": query,
                "found": False,
                "position": None,
                "confidence": 0.0,
                "relevancy": None,
                "object_id": None,
                "extent_min": None,
                "extent_max": None,
                "matched": None,
                "annotation": None,
                "message": f"not found: the map has no instance, so {query!r} cannot be located",
            }
        answer = fused[0]
        hit = answer.hit
        found = bool(answer.relevancy > FOUND_RELEVANCY)
        relevancy = _finite(answer.relevancy)
        by_annotation = answer.matched == "annotation"
        message = (
            f"found {query!r}: instance {hit.id}"
            + (f" (by its annotation {answer.annotation!r})" if by_annotation else "")
            if found
            else f"not found: no instance matches {query!r} better than the canonical negatives "
            f"(best: instance {hit.id}, relevancy {relevancy})"
        )
        return {
            "query": query,
            "found": found,
            "position": _floats(hit.centroid),
            "confidence": relevancy_confidence(answer.relevancy),
            "relevancy": relevancy,
            "object_id": int(hit.id),
            "extent_min": _floats(hit.extent_min),
            "extent_max": _floats(hit.extent_max),
            "matched": answer.matched,
            "annotation": answer.annotation if by_annotation else None,
            "message": message,
        }

    def render_view(
        self,
        pose: object = None,
        object_id: object = None,
        query: object = None,
        width: object = None,
        height: object = None,
    ) -> RenderedView:
        """Render a view as a PNG: the field's color, or a query's relevance in a colormap (JET, red = high).

        Args:
            pose: 4x4 camera-to-world pose (OpenCV camera: x right, y down, z forward), nested lists or 16
                numbers row-major. Give this or ``object_id``.
            object_id: An instance id: the camera looks at its centroid from the direction of the closest recorded
                camera, among those of the frames the instance was seen in (``first_frame`` to ``last_frame``),
                whose image contains the centroid (no occlusion test), from a distance that frames its box
                (:func:`~o2vmap.agent.viewpoint.object_view_pose`).
            query: When given, render this text's relevance instead of color.
            width: Image width in pixels (default: the run camera's, at most 640x480 pixels in all).
            height: Image height in pixels (default: from ``width`` and the camera's aspect ratio). A size of
                another aspect ratio than the camera's keeps its pixels square: one focal scale for both axes,
                the centered crop (:func:`~o2vmap.geometry.view_intrinsics`).

        Returns:
            The PNG and its description.

        Raises:
            ToolArgumentError: Neither or both of ``pose`` / ``object_id``, a malformed or non-rigid ``pose``, an
                unknown ``object_id``, an empty ``query``, a size out of range, or a color view of a run without a
                neural field.
        """
        w, h = check_size(width, height, (self.intrinsics.width, self.intrinsics.height))
        intrinsics = view_intrinsics(self.intrinsics, w, h)
        text = None if query is None else check_text(query, "query")
        if (pose is None) == (object_id is None):
            raise ToolArgumentError("pose, object_id: give exactly one (a 4x4 camera-to-world pose or an instance id)")
        if text is None and self.mapper.trainer is None:
            raise ToolArgumentError("query: this run has no neural field (field.enabled = false); give a query")
        import cv2

        from o2vmap.io.ply import colormap

        with self._lock:
            reference = None
            ident = None
            if object_id is not None:
                ident = check_int(object_id, "object_id", 0)
                item = next((i for i in self.mapper.instances() if i["id"] == ident), None)
                if item is None:
                    raise ToolArgumentError(f"object_id: no instance {ident} ({_known_ids(self.mapper.instances())})")
                camera_pose, reference = object_view_pose(
                    item["centroid"],
                    item["extent_min"],
                    item["extent_max"],
                    intrinsics.matrix(),
                    w,
                    h,
                    self.camera_poses,
                    self._seen_in(item),
                )
            else:
                try:
                    camera_pose = check_pose(pose, "pose", flat=True)
                except ValueError as exc:
                    raise ToolArgumentError(str(exc)) from exc
            if text is not None:
                relevance = self.mapper.render_relevance(text, camera_pose, intrinsics)
                rgb = colormap(relevance.ravel()).reshape(h, w, 3)
            else:
                view = self.mapper.trainer.render(camera_pose, intrinsics.matrix(), w, h)
                rgb = (np.clip(np.nan_to_num(view.color), 0.0, 1.0) * 255.0).round().astype(np.uint8)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
        if not ok:
            raise RuntimeError("render_view: PNG encoding failed")
        info = {
            "mode": "color" if text is None else "relevance",
            "width": w,
            "height": h,
            "pose": [_floats(row) for row in camera_pose],
            "object_id": ident,
            "query": text,
            "reference_frame": reference,
        }
        return RenderedView(png=png.tobytes(), info=info)

    def _seen_in(self, item: dict[str, Any]) -> np.ndarray | None:
        """Which recorded cameras belong to the frames an instance was seen in (None when frames are unknown)."""
        if self.camera_frames is None or "first_frame" not in item or "last_frame" not in item:
            return None
        return (self.camera_frames >= int(item["first_frame"])) & (self.camera_frames <= int(item["last_frame"]))

    def annotations(self, object_id: object = None) -> dict[str, Any]:
        """What the agent learned about the instances (their annotations), oldest first.

        Args:
            object_id: One instance's id; None: every instance's.

        Returns:
            ``{"object_id", "count", "annotations": [{"uid", "object_id", "text", "time", "pose", "source"}]}``
            (embeddings are left out), plus ``error`` when the run's annotations file cannot be used.

        Raises:
            ToolArgumentError: ``object_id`` is not an id of the map's instances.
        """
        ident = None
        if object_id is not None:
            ident = check_int(object_id, "object_id", 0)
            with self._lock:
                items = self.mapper.instances()
            if not any(int(i["id"]) == ident for i in items):
                raise ToolArgumentError(f"object_id: no instance {ident} ({_known_ids(items)})")
        found = self.memory.annotations if ident is None else self.memory.for_object(ident)
        records = []
        for a in found:
            record = a.to_json()
            del record["embedding"]
            records.append(record)
        out: dict[str, Any] = {"object_id": ident, "count": len(records), "annotations": records}
        if self.memory.error:
            out["error"] = self.memory.error
        return out

    def describe(self, object_ids: list[int], labels: list[str]) -> dict[int, dict[str, Any]]:
        """Each instance's best-matching label among ``labels`` (LERF relevancy of its feature) and its annotations.

        Args:
            object_ids: Instance ids (unknown ones are left out).
            labels: Candidate labels, e.g. the run's class names and the objects the map has found so far.

        Returns:
            ``{id: {"label", "label_relevancy", "annotations": [texts]}}``; ``label`` is None without labels.
        """
        from o2vmap.perception.relevancy import relevancy

        labels = list(dict.fromkeys(t.strip() for t in labels if isinstance(t, str) and t.strip()))
        with self._lock:
            table = self.mapper.voxel_map.instances()
            row_of = {int(i): r for r, i in enumerate(table["ids"])}
            rows = [(int(i), row_of[int(i)]) for i in dict.fromkeys(object_ids) if int(i) in row_of]
            rel = None
            if rows and labels:
                features = table["features"][[r for _, r in rows]]
                text = self.mapper.text
                rel = relevancy(features, text.encode_many(labels), text.negative_features)
        out: dict[int, dict[str, Any]] = {}
        for k, (ident, _) in enumerate(rows):
            best = None if rel is None else int(np.argmax(rel[k]))
            out[ident] = {
                "label": None if best is None else labels[best],
                "label_relevancy": None if best is None else _finite(rel[k, best]),
                "annotations": [a.text for a in self.memory.for_object(ident)],
            }
        return out

    def known_labels(self) -> list[str]:
        """Names the run knows for its objects: its ground-truth class names (when recorded) and annotation texts."""
        classes = {}
        if self.run_info is not None:
            classes = self.run_info.run.get("classes") or {}
        names = [str(v) for v in (classes.values() if isinstance(classes, dict) else [])]
        return list(dict.fromkeys(names + [a.text for a in self.memory.annotations]))

    def map_info(self) -> dict[str, Any]:
        """What the map holds and how it was made.

        Returns:
            ``frames``, ``semantic_frames``, ``base_voxels``, ``leaves``, ``instances``, ``segmenter``, ``embedder``,
            ``simulated_features``, ``field_enabled``, ``config`` (voxel size, split depth and threshold, scales,
            semantic interval, instance merge settings, query negatives), ``camera`` (the view intrinsics),
            ``recorded_poses`` and, for a run folder, ``run`` (folder, generation, dataset).
        """
        mapper = self.mapper
        config = mapper.config
        with self._lock:
            summary = mapper.summary()
        core = config.core
        out: dict[str, Any] = {
            "frames": int(summary["frames"]),
            "semantic_frames": int(summary["semantic_frames"]),
            "base_voxels": int(summary["base_voxels"]),
            "leaves": int(summary["leaves"]),
            "instances": int(summary["instances"]),
            "segmenter": str(config.perception.segmenter),
            "embedder": str(summary["embedder"]),
            "feature_dim": int(mapper.embedder.dim),
            "simulated_features": bool(summary["simulated_features"]),
            "field_enabled": mapper.trainer is not None,
            "config": {
                "voxel_size": float(core.voxel_size),
                "max_depth": int(core.max_depth),
                "split_threshold": float(core.split_threshold),
                "num_scales": int(core.num_scales),
                "semantic_every": int(config.semantic_every),
                "instance_alpha": float(core.instance_alpha),
                "instance_min_points": int(core.instance_min_points),
                "negatives": list(config.query.negatives),
                "ablation": str(config.ablation),
            },
            "camera": {k: getattr(self.intrinsics, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
            "recorded_poses": 0 if self.camera_poses is None else len(self.camera_poses),
            "annotations": len(self.memory),
        }
        if self.run_info is not None:
            out["run"] = {
                "path": str(self.run_info.path),
                "generation": int(self.run_info.generation),
                "dataset": self.run_info.run.get("dataset"),
            }
        return out


def _recorded_poses(mapper: Any, info: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(poses, frame numbers)`` of the run's mapped frames, else ``(keyframe poses, None)``, else ``(None, None)``.

    The mapped frames come from :func:`o2vmap.io.run_access.run_poses` (which logs why when it finds none).
    """
    from o2vmap.io.run_access import run_poses

    poses, frames = run_poses(info)
    if len(poses):
        return poses, frames
    keyframes = list(getattr(mapper.trainer, "keyframes", None) or [])
    if not keyframes:
        return None, None
    _LOG.warning("object views use the %d poses of the field's keyframe window", len(keyframes))
    return np.stack([np.asarray(k.pose, np.float64).reshape(4, 4) for k in keyframes]), None


def _known_ids(items: list[dict[str, Any]]) -> str:
    """``"known ids: 0, 1, 2"`` (the first 20), or that the map has none."""
    ids = sorted(int(i["id"]) for i in items)
    if not ids:
        return "the map has no instance"
    more = f", ... ({len(ids)} in all)" if len(ids) > 20 else ""
    return "known ids: " + ", ".join(str(i) for i in ids[:20]) + more


def _object_json(item: dict[str, Any]) -> dict[str, Any]:
    """One instance of :meth:`Mapper.instances` as ``list_objects`` reports it (with its box ``size``)."""
    lo, hi = np.asarray(item["extent_min"]), np.asarray(item["extent_max"])
    return {
        "id": int(item["id"]),
        "centroid": _floats(item["centroid"]),
        "extent_min": _floats(lo),
        "extent_max": _floats(hi),
        "size": _floats(hi - lo),
        "point_count": int(item["point_count"]),
        "observations": int(item["observations"]),
        "first_frame": int(item["first_frame"]),
        "last_frame": int(item["last_frame"]),
    }


def _finite(value: float) -> float | None:
    """A JSON-safe float: rounded to 6 decimals, None for NaN / infinity."""
    value = float(value)
    return round(value, 6) if math.isfinite(value) else None


def _floats(values: Any) -> list[float | None]:
    """Numbers (any array-like) as a flat list of JSON-safe floats (see :func:`_finite`)."""
    return [_finite(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]
