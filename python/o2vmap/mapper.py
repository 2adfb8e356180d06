"""The online mapper: the one place that wires the field, perception, the semantic glue and the Rust core.

Per frame (:meth:`Mapper.add_frame`): the field (if enabled) allocates voxels from depth and runs its optimisation
steps; on the frames the schedule picks (``perception.schedule``: every ``semantic_every``-th frame, or the frames
that see surface no perceived frame has seen well, :mod:`o2vmap.semantic.schedule`) perception segments and embeds
the image and the masks are integrated into the core (feature queues, adaptive splitting, voting) and into the
retrieval map. Queries (:meth:`query`, :meth:`voxel_relevance`, :meth:`render_relevance`, :meth:`segment`) work at
any moment, also from another thread while frames are being added (a lock serialises them with integration).

Perception runs in the calling thread, or with ``config.perception.background`` in one worker thread (torch and
the core release the GIL, so on two cores segmentation overlaps the field's steps), or with
``perception.executor = "ray"`` on a pool of Ray actors (:mod:`o2vmap.executors`); frames go to perception
through :meth:`Mapper._submit_perception` and their observations are integrated in frame order, as soon as they
are ready. When more than ``perception.max_pending`` frames wait, ``perception.when_busy`` says what happens:
``wait``: ``add_frame`` waits for the oldest; ``replace``: it never waits, and a newer frame that adds more
replaces a waiting one that has not started. Call :meth:`flush` (or :meth:`close`) at the end of a stream before
the last queries; :meth:`close` also stops the executor (a Ray pool's actors, and a local Ray cluster the mapper
started).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap import _core
from o2vmap.config import MapperConfig
from o2vmap.datasets.frame import Frame, check_frame
from o2vmap.executors import ExecutorCounters, PerceptionExecutor, make_perception_executor
from o2vmap.geometry import Intrinsics, backproject_depth, check_intrinsics, check_pose
from o2vmap.perception.embedder import Embedder
from o2vmap.perception.segmenter import Segmenter
from o2vmap.semantic.integrate import integrate_observation
from o2vmap.semantic.perceive import perceive, uses_ground_truth
from o2vmap.semantic.queries import InstanceHit, TextEncoder, leaf_relevance, query_instances
from o2vmap.semantic.queries import voxel_relevance as _voxel_relevance
from o2vmap.semantic.render import (
    RelevanceSamples,
    adaptive_threshold,
    composite_relevance,
    samples_from_depth,
    samples_from_field,
    samples_from_voxels,
    segment_mask,
)
from o2vmap.semantic.schedule import (
    Coverage,
    Decision,
    FrameView,
    NoveltyRule,
    ViewCoverage,
    decide,
    frame_view,
    novelty,
    pick_replacement,
    record_stride,
)


@dataclass(frozen=True)
class LeafSnapshot:
    """The map's leaf voxels and instance table at one moment (:meth:`Mapper.leaf_snapshot`)."""

    leaf_ids: np.ndarray
    """``(N,)`` int64 leaf node ids, ascending."""
    centers: np.ndarray
    """``(N, 3)`` float32 leaf voxel centers (world, meters)."""
    sizes: np.ndarray
    """``(N,)`` float32 leaf voxel sides (meters)."""
    colors: np.ndarray | None
    """``(N, 3)`` uint8 RGB of the field at each center; None when not asked for or without a field."""
    instances: dict[str, np.ndarray]
    """The core's instance table (``ids``, ``centroids``, ``extent_min``, ``extent_max``, ``point_counts``, ...)."""


@dataclass(eq=False)
class _Pending:
    """A frame submitted to perception and not integrated yet."""

    frame: Frame
    future: Future[Any]
    view: FrameView
    """What the frame sees (for the novelty of later frames, and recorded when it is integrated)."""
    score: float | None
    """Its novelty when it was submitted."""
    position: int
    """Frames the mapper had added before it."""
    seen: ViewCoverage | None = None
    """Its view by base voxel, once the frame is admitted (its voxels allocated)."""


class Mapper:
    """Online open-vocabulary mapper over a stream of posed RGB-D frames.

    Example:
        >>> mapper = Mapper(MapperConfig.preset("cpu"))  # doctest: +SKIP
        >>> for frame in dataset:  # doctest: +SKIP
        ...     mapper.add_frame(frame)
        >>> hits = mapper.query("mug")  # doctest: +SKIP
    """

    def __init__(
        self,
        config: MapperConfig | None = None,
        *,
        segmenter: Segmenter | None = None,
        embedder: Embedder | None = None,
        classes: Mapping[int, str] | None = None,
        state: Mapping[str, Any] | None = None,
    ) -> None:
        """Build the map, the field and (unless injected) the perception models.

        Args:
            config: Settings (``MapperConfig()`` when None).
            segmenter: A segmenter to use instead of building ``config.perception.segmenter``.
            embedder: An embedder to use instead of building ``config.perception.embedder``.
            classes: Class name per ground-truth instance id; required by the ``oracle`` embedder (which makes
                simulated features from ground truth).
            state: Start from a :meth:`state_dict` (its map, field and counters) instead of an empty map; the
                same as :meth:`from_state`.

        Raises:
            TypeError: ``config`` is not a :class:`MapperConfig`.
            ValueError: A setting of ``config`` has a wrong type or is out of range (the message names its dotted
                key).
            MapperStateError: ``state`` is malformed or does not fit ``config`` (the error's ``key`` names the part).
        """
        if config is None:
            config = MapperConfig()
        if not isinstance(config, MapperConfig):
            raise TypeError(f"config: expected a MapperConfig, got {type(config).__name__}")
        config.validate()  # every value's type and range, named by its dotted key, before anything is built
        self.config = config
        if config.num_threads:
            _core.set_num_threads(int(config.num_threads))
            import cv2

            cv2.setNumThreads(int(config.num_threads))
        deferred_field = state is not None and callable(state.get("trainer")) if isinstance(state, Mapping) else False
        if segmenter is None or embedder is None or (config.field.enabled and not deferred_field):
            _torch_threads(config)  # torch models are built here (a deferred field sets them when it is built)
        elif "torch" in sys.modules:
            _torch_threads(config)  # injected models may be torch's
        pc = config.perception
        self._injected = (segmenter is not None, embedder is not None)  # a Ray pool copies injected models
        if segmenter is None:
            from o2vmap.perception.registry import build_segmenter

            segmenter = build_segmenter(pc.segmenter, pc.segmenters)
        if embedder is None:
            from o2vmap.perception.registry import build_embedder

            embedder = build_embedder(pc.embedder, pc.embedders)
        self.segmenter = segmenter
        self.embedder = embedder
        self.classes = {int(k): str(v) for k, v in (classes or {}).items()}
        if getattr(embedder, "name", "") == "oracle" and not self.classes:
            raise ValueError("classes: the oracle embedder needs the class name of each ground-truth instance id")
        restored = None if state is None else _State(state)
        self._lock = threading.RLock()
        self.map, self.trainer = _map_and_trainer(config, int(embedder.dim), restored)
        self.text = TextEncoder(embedder, config.query.negatives)
        self.frames_added = 0
        self.semantic_frames = 0
        self.totals: dict[str, float] = {}
        self.last_frame: Frame | None = None
        self._view_cache: tuple[tuple[Any, ...], RelevanceSamples] | None = None
        self._pending: list[_Pending] = []
        self._executor: PerceptionExecutor | None = None
        self._past_counters = ExecutorCounters()  # of executors already shut down
        self._coverage: Coverage | None = None  # what the perceived frames saw; built on first use
        self._last_submitted: int | None = None  # position of the last frame submitted to perception
        self.decisions: dict[str, int] = {}
        """How many frames the schedule perceived or skipped, by reason (:mod:`o2vmap.semantic.schedule`)."""
        self.replaced = 0
        """Frames whose waiting perception a newer frame replaced (``when_busy = "replace"``)."""
        self.lag_waits = 0
        """Frames whose ``add_frame`` waited for perception to catch up (``perception.max_lag``)."""
        if restored is not None:
            self._set_counters(restored)

    # ------------------------------------------------------------------ mapping

    @property
    def trainer(self) -> Any:
        """The field trainer (:class:`o2vmap.field.trainer.FieldTrainer`), None without a field.

        A field whose state was given as a loader (``state["trainer"]`` a callable, see :meth:`from_state`) is
        built here, on first use (rendering, field colors, the mesh, mapping, saving): a mapper loaded to answer
        text queries never imports torch for it.

        Raises:
            MapperStateError: The deferred field state is malformed or does not fit ``config.field``.
        """
        trainer = self._trainer
        if isinstance(trainer, _DeferredTrainer):
            with self._lock:
                if isinstance(self._trainer, _DeferredTrainer):
                    self._trainer = self._trainer.build()
                trainer = self._trainer
        return trainer

    @trainer.setter
    def trainer(self, value: Any) -> None:
        self._trainer = value

    @property
    def field_loaded(self) -> bool:
        """False while a deferred field has not been built yet (True without a field or once it is built)."""
        return not isinstance(self._trainer, _DeferredTrainer)

    @property
    def voxel_map(self) -> Any:
        """The core ``o2vmap._core.VoxelMap`` (same object as :attr:`map`)."""
        return self.map

    @property
    def simulated(self) -> bool:
        """True when the language features are simulated from ground truth (the ``oracle`` embedder)."""
        return bool(getattr(self.embedder, "simulated", False))

    def add_frame(self, frame: Frame) -> dict[str, Any]:
        """Map one frame, all or nothing.

        The frame is checked whole before anything changes (:func:`o2vmap.datasets.frame.check_frame`: index,
        intrinsics by :func:`~o2vmap.geometry.check_intrinsics`, pose by :func:`~o2vmap.geometry.check_pose`,
        ``rgb`` / ``depth`` / ``instances`` of the intrinsics' size and of their dtypes; the ground-truth
        ``instances`` when a ground-truth backend needs them). Depth values that are 0, negative, NaN or infinite
        are no measurement (skipped), not an error; a frame without any depth in range still counts as a frame.
        A refused frame changes nothing: no voxels, no field step, nothing queued for perception (a waiting
        frame it was to replace keeps its place), :attr:`frames_added` unchanged. Then the schedule decides
        whether the frame is perceived (``perception.schedule``, ``perception.when_busy``), the field steps (or,
        without a field, base voxels are allocated from the depth) and, on a semantic frame, perception is kept
        for integration; when the field step fails for a reason the checks cannot see, the frame's perception is
        dropped, :attr:`frames_added` is unchanged and the error carries a note saying what the step had changed.

        Args:
            frame: The next posed RGB-D frame.

        Returns:
            Per-frame stats: ``frame``, ``semantic`` (whether the frame went to perception), ``perception`` (why
            or why not: a reason of :data:`o2vmap.semantic.schedule.PERCEIVE_REASONS` or ``SKIP_REASONS``),
            ``novelty`` (the share of the image not seen well by perceived frames, None without measured depth),
            ``replaced`` (the index of the waiting frame it replaced, when it did), ``lag_wait`` (True when it waited for
            perception to catch up, ``perception.max_lag``), ``integrated`` (indices of the
            frames whose perception was integrated in this call), ``seconds`` per stage (``field``, ``segment``,
            ``embed``, ``integrate``, ``wait``, ``total``), ``field_loss``, ``new_voxels``, the core's
            integration counters (``pixels_used``, ``voxels_allocated``, ``splits``, ``votes``, ...), ``masks``,
            ``instances_observed`` / ``_new`` / ``_merged``, and map totals ``base_voxels``, ``leaves``,
            ``instances``.

        Raises:
            TypeError: ``frame`` is not a :class:`~o2vmap.datasets.Frame`, or one of its fields has the wrong type.
            ValueError: A field of the frame fails its check (the message names ``Frame.<field>`` and the frame's
                index), or a ground-truth backend is used and the frame has no ``instances``.
        """
        frame = check_frame(frame)
        t0 = time.perf_counter()
        index = self.frames_added
        K = frame.intrinsics.matrix()
        view, decision, score, replace = self._schedule(frame, K, index)
        semantic = decision.perceive
        if semantic and (uses_ground_truth(self.segmenter) or uses_ground_truth(self.embedder)):
            if frame.instances is None:
                raise ValueError(
                    f"Frame.instances (frame {frame.index}): the gt segmenter / oracle embedder need the "
                    "ground-truth instance map"
                )
        stats: dict[str, Any] = {
            "frame": int(frame.index),
            "semantic": semantic,
            "perception": decision.reason,
            "novelty": None if score is None else round(score, 4),
        }
        seconds: dict[str, float] = {}
        near, far = self.config.field.sampling.near, self.config.field.sampling.far
        with np.errstate(invalid="ignore"):
            has_depth = bool(np.any((frame.depth > near) & (frame.depth < far)))  # the field's valid pixels
        queued = len(self._pending)
        base_voxels = int(self.map.num_base_voxels)
        replaced_at: int | None = None
        if semantic:  # started before the field step, so that background perception overlaps it
            entry = _Pending(frame, self._submit_perception(frame), view, score, index)
            self._pending.append(entry)
            if replace is not None and replace.future.cancel():  # not started: the newer frame takes its place
                replaced_at = self._pending.index(replace)
                self._pending.remove(replace)
                queued -= 1
        try:
            with self._lock:
                t1 = time.perf_counter()
                if self.trainer is not None and has_depth:
                    step = self.trainer.step(frame)
                    stats["field_loss"] = float(step.loss)
                    stats["new_voxels"] = int(step.new_voxels)
                elif not semantic or self.config.perception.background:
                    stats["new_voxels"] = self._allocate_from_depth(frame, K)
                seconds["field"] = time.perf_counter() - t1
                self.frames_added += 1
                self.last_frame = frame
        except BaseException as exc:  # not admitted: this frame's perception is dropped, nothing else is queued
            for pending in self._pending[queued:]:
                pending.future.cancel()
            del self._pending[queued:]
            if replace is not None and replaced_at is not None:  # the frame it replaced gets its place back
                replace.future = self._submit_perception(replace.frame)
                self._pending.insert(replaced_at, replace)
            grown = int(self.map.num_base_voxels) - base_voxels
            stepped = self.trainer is not None and has_depth
            changed = f"it had allocated {grown} base voxels" + (" and may have updated the field" if stepped else "")
            if hasattr(exc, "add_note"):  # Python >= 3.11
                exc.add_note(
                    f"o2vmap: frame {frame.index} was not admitted: nothing was queued for perception and "
                    f"frames_added stays {self.frames_added}; before the field step failed, {changed}"
                )
            raise
        self.decisions[decision.reason] = self.decisions.get(decision.reason, 0) + 1
        if semantic:
            self._last_submitted = index
            entry.view = self._recorded_view(frame, K, view)
            entry.seen = ViewCoverage(
                self.map.base_of_points(entry.view.points), entry.view.distance, entry.view.cosine
            )
        if replace is not None and replaced_at is not None:
            self.replaced += 1
            stats["replaced"] = int(replace.frame.index)
        # integrate finished perception in frame order; with when_busy = "wait", wait while more than max_pending
        # frames are queued
        t2 = time.perf_counter()
        keep = self.config.perception.max_pending if self._waits() else None
        lag = self.config.perception.max_lag if not self._waits() else 0
        integrated = self._integrate_ready(keep=keep, stats=stats, seconds=seconds, lag=(index, lag) if lag else None)
        if stats.get("lag_wait"):
            self.lag_waits += 1
        seconds["wait"] = time.perf_counter() - t2 - seconds.get("integrate", 0.0)
        stats["integrated"] = integrated
        stats["base_voxels"] = int(self.map.num_base_voxels)
        stats["leaves"] = int(self.map.num_leaves)
        if self.config.core.max_leaves or self.config.core.max_feature_bytes:
            # the field's allocation refuses silently at the budget: say when the map is full
            stats["budget_reached"] = bool(stats.get("budget_reached")) or bool(self.map.budget()["full"])
        stats["instances"] = int(self.map.num_instances)
        seconds["total"] = time.perf_counter() - t0
        stats["seconds"] = seconds
        for key, value in seconds.items():
            self.totals[key] = self.totals.get(key, 0.0) + value
        return stats

    def flush(self) -> dict[str, Any]:
        """Wait for pending background perception and integrate it (no-op when nothing is pending).

        Returns:
            The summed integration counters, ``integrated`` frame indices and ``seconds``; the wait counts in the
            run's total time (and so in :attr:`fps`).
        """
        t0 = time.perf_counter()
        stats: dict[str, Any] = {}
        seconds: dict[str, float] = {}
        stats["integrated"] = self._integrate_ready(keep=0, stats=stats, seconds=seconds)
        seconds["total"] = time.perf_counter() - t0
        seconds["wait"] = seconds["total"] - seconds.get("integrate", 0.0)
        stats["seconds"] = seconds
        for key, value in seconds.items():
            self.totals[key] = self.totals.get(key, 0.0) + value
        return stats

    def close(self) -> None:
        """Integrate pending perception and stop the executor (a Ray pool's actors and a local cluster it started).

        The executor is stopped even when integrating the pending perception raises; a later :meth:`add_frame`
        starts a new one.
        """
        try:
            self.flush()
        finally:
            if self._executor is not None:
                executor, self._executor = self._executor, None
                self._past_counters = self._past_counters.add(executor.counters)
                executor.shutdown()

    def _submit_perception(self, frame: Frame) -> Future[Any]:
        """Hand a frame to the perception executor (built on first use) and return its future.

        The one place frames go to perception: the returned future's result is the frame's
        :class:`~o2vmap.semantic.integrate.SemanticObservation` (None: the executor gave up on it);
        :meth:`Future.cancel` withdraws a submission that has not started (a frame replaced under backpressure).
        Without ``perception.background`` the frame's perception has finished when this returns: its error is
        raised here, before the frame is admitted.
        """
        if self._executor is None:
            injected_segmenter, injected_embedder = self._injected
            self._executor = make_perception_executor(
                self.config,
                self._perceive,
                classes=self.classes,
                segmenter=self.segmenter if injected_segmenter else None,
                embedder=self.embedder if injected_embedder else None,
                expect_embedder=(str(getattr(self.embedder, "name", "")), int(self.embedder.dim)),
            )
        future = self._executor.submit(frame)
        if not self.config.perception.background:
            future.result()
        return future

    @property
    def perception_executor(self) -> PerceptionExecutor | None:
        """The running perception executor (None before the first semantic frame and after :meth:`close`)."""
        return self._executor

    def perception_counters(self) -> dict[str, Any]:
        """What the perception executors did so far, summed over the executors this mapper used.

        Returns:
            ``submitted``, ``completed``, ``retries`` (frames sent again after their Ray actor died), ``restarts``
            (actors replaced), ``skipped`` and ``skipped_frames`` (frames given up after too many deaths; never
            integrated).
        """
        counters = self._past_counters
        if self._executor is not None:
            counters = counters.add(self._executor.counters)
        return counters.as_dict()

    # ------------------------------------------------------------------ perception schedule

    @property
    def pending_frames(self) -> list[int]:
        """Indices of the frames submitted to perception and not integrated yet, in frame order."""
        return [int(p.frame.index) for p in self._pending]

    def _waits(self) -> bool:
        """Whether ``add_frame`` waits for perception when more than ``max_pending`` frames are queued."""
        pc = self.config.perception
        return not pc.background or pc.when_busy == "wait"

    def _schedule(
        self, frame: Frame, K: np.ndarray, position: int
    ) -> tuple[FrameView, Decision, float | None, _Pending | None]:
        """The frame's view and novelty, the schedule's decision, and the waiting frame it replaces (or None).

        Changes nothing: the caller applies the decision once the frame is admitted.
        """
        pc = self.config.perception
        rule = self._novelty_rule()
        view = frame_view(
            frame.depth,
            K,
            frame.pose,
            stride=rule.stride,
            depth_min=self.config.core.depth_min,
            depth_max=self.config.core.depth_max,
        )
        ids = self.map.base_of_points(view.points)  # before the frame's step: its new surface has no voxel yet
        coverage = self._seen_coverage()
        score = novelty(view, ids, [coverage, *(p.seen for p in self._pending if p.seen is not None)], rule)
        since = None if self._last_submitted is None else position - self._last_submitted
        decision = decide(pc.schedule, position, since, score, self.config.semantic_every, rule)
        if not decision.perceive or self._waits():
            return view, decision, score, None
        running = [p for p in self._pending if not p.future.done()]
        workers = self._executor.capacity if self._executor is not None else 1
        if len(running) < workers + pc.max_pending:
            return view, decision, score, None
        # backpressure: compare with each waiting frame, both scored against everything seen but that frame
        queued = [p for p in running if not p.future.running()]
        new_scores, queued_scores = [], []
        for waiting in queued:
            others = [coverage, *(p.seen for p in self._pending if p is not waiting and p.seen is not None)]
            new_scores.append(novelty(view, ids, others, rule) or 0.0)
            waiting_ids = self.map.base_of_points(waiting.view.points)
            queued_scores.append(novelty(waiting.view, waiting_ids, others, rule) or 0.0)
        choice = pick_replacement(new_scores, queued_scores)
        if choice is None:
            return view, Decision(False, "busy"), score, None
        return view, decision, score, queued[choice]

    def _recorded_view(self, frame: Frame, K: np.ndarray, view: FrameView) -> FrameView:
        """The view a perceived frame is recorded with: ``view``, or a denser one where its samples would skip voxels."""
        core = self.config.core
        stride = self.config.perception.novelty.stride
        dense = record_stride(frame.depth, K, core.voxel_size, stride, core.depth_max)
        if dense == stride:
            return view
        return frame_view(frame.depth, K, frame.pose, stride=dense, depth_min=core.depth_min, depth_max=core.depth_max)

    def _novelty_rule(self) -> NoveltyRule:
        nc = self.config.perception.novelty
        return NoveltyRule(
            threshold=nc.threshold,
            min_gap=nc.min_gap,
            max_gap=nc.max_gap,
            distance_ratio=nc.distance_ratio,
            max_angle_deg=nc.max_angle_deg,
            stride=nc.stride,
        )

    def _seen_coverage(self) -> Coverage:
        """What the integrated perceived frames saw; for a map given as a state, its observed voxels."""
        if self._coverage is None:
            self._coverage = Coverage.from_map(self.map) if self.semantic_frames else Coverage()
        return self._coverage

    def _perceive(self, frame: Frame) -> Any:
        return perceive(
            frame.rgb,
            self.segmenter,
            self.embedder,
            instances=frame.instances,
            classes=self.classes,
            max_side=self.config.perception.max_side,
            min_mask_area=self.config.perception.min_mask_area,
        )

    def _integrate_ready(
        self,
        keep: int | None,
        stats: dict[str, Any],
        seconds: dict[str, float],
        lag: tuple[int, int] | None = None,
    ) -> list[int]:
        """Integrate pending observations in frame order: finished ones, and older ones while more than ``keep``.

        ``keep=None``: only the finished ones (never waits), and with ``lag = (position, max_lag)`` also the oldest
        while it is more than ``max_lag`` frames behind ``position`` (``perception.max_lag``; a wait for an
        unfinished one sets ``stats["lag_wait"]``).
        """
        done: list[int] = []
        coverage = self._seen_coverage()
        while self._pending:
            head = self._pending[0]
            if not head.future.done() and not (keep is not None and len(self._pending) > keep):
                if lag is None or lag[0] - head.position <= lag[1]:
                    break
                stats["lag_wait"] = True
            entry = self._pending.pop(0)
            frame = entry.frame
            observation = entry.future.result()
            if observation is None:  # the executor gave up on it (its Ray actors kept dying): counted, not integrated
                stats.setdefault("perception_skipped", []).append(int(frame.index))
                continue
            with self._lock:
                t = time.perf_counter()
                core_stats, _ = integrate_observation(
                    self.map,
                    frame.depth,
                    frame.intrinsics.matrix(),
                    frame.pose,
                    observation,
                    frame_index=int(frame.index),
                    point_stride=self.config.perception.instance_point_stride,
                )
                seconds["integrate"] = seconds.get("integrate", 0.0) + time.perf_counter() - t
                self.semantic_frames += 1
                view = entry.view  # what it saw, now that its voxels are allocated
                coverage.add(self.map.base_of_points(view.points), view.distance, view.cosine)
            seconds["segment"] = seconds.get("segment", 0.0) + observation.seconds_segment
            seconds["embed"] = seconds.get("embed", 0.0) + observation.seconds_embed
            for key, value in core_stats.items():
                stats[key] = stats.get(key, 0) + value
            done.append(int(frame.index))
        return done

    def _allocate_from_depth(self, frame: Frame, K: np.ndarray) -> int:
        """Allocate base voxels from a strided grid of the frame's depth (used when the field is off)."""
        points, _ = backproject_depth(
            frame.depth,
            K,
            frame.pose,
            stride=self.config.field_allocate_stride,
            depth_min=self.config.core.depth_min,
            depth_max=self.config.core.depth_max,
        )
        origin = np.ascontiguousarray(frame.pose[:3, 3], dtype=np.float32)  # within a budget, nearest first
        return int(self.map.allocate_points(points, origin))

    @property
    def fps(self) -> float:
        """Mapped frames per second so far (wall time of :meth:`add_frame`, perception included)."""
        total = self.totals.get("total", 0.0)
        return self.frames_added / total if total > 0 else float("nan")

    # ------------------------------------------------------------------ queries

    def query(self, text: str, top_k: int = 5) -> list[InstanceHit]:
        """Instances of the retrieval map that best match a text query (cosine ranking), best first."""
        feature = self.text.encode(text)
        with self._lock:
            return query_instances(self.map, feature, self.text.negative_features, top_k)

    def voxel_relevance(self, text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-leaf relevancy: ``(leaf_ids (L,) int64, relevancy (L,) float32, centers (L, 3) float32)``.

        Relevancy is LERF's (min over the negatives of the pairwise softmax), 0 for leaves never observed.
        """
        feature = self.text.encode(text)
        with self._lock:
            return _voxel_relevance(self.map, feature, self.text.negative_features)

    def render_relevance(
        self,
        text: str,
        pose: np.ndarray,
        intrinsics: Intrinsics | np.ndarray,
        size: tuple[int, int] | None = None,
        depth: np.ndarray | None = None,
    ) -> np.ndarray:
        """Relevance image of a view: float32 ``(H, W)`` in ``[0, 1]``.

        Samples per pixel come from ``config.query.render_source`` (``auto``: the measured ``depth`` when given,
        else the field's rendered near-surface samples and weights when the field is enabled, else the first
        allocated voxel along each ray); each sample takes its leaf's relevancy; pixels composite them by weight
        (see :func:`o2vmap.semantic.render.composite_relevance`).

        Args:
            text: The query.
            pose: ``(4, 4)`` camera-to-world (OpenCV), rigid (:func:`~o2vmap.geometry.check_pose`).
            intrinsics: :class:`~o2vmap.geometry.Intrinsics` (rescaled to ``size`` if it differs) or a ``(3, 3)``
                matrix of a ``size`` image (:func:`~o2vmap.geometry.check_intrinsics`).
            size: ``(W, H)``; default: the intrinsics' size (required with a matrix).
            depth: Optional measured depth ``(H, W)`` of this view, float meters.

        Raises:
            ValueError: A pose, intrinsics, size or depth that fails its check (named).
            TypeError: ``depth`` is not a float array.
        """
        relevance, _, _ = self._render(text, pose, intrinsics, size, depth)
        return relevance

    def segment(
        self,
        text: str,
        pose: np.ndarray,
        intrinsics: Intrinsics | np.ndarray,
        size: tuple[int, int] | None = None,
        depth: np.ndarray | None = None,
    ) -> np.ndarray:
        """Boolean mask ``(H, W)`` of the query in a view.

        Rule (``config.query.segment_rule``): ``threshold`` keeps pixels whose rendered relevance reaches
        ``max(segment_floor, median + segment_ratio * (max - median))`` of the relevancy over all observed leaves
        (so a query whose best voxel is no better than the negatives segments nothing); ``instance`` keeps pixels
        whose surface point lies in the top instance's box (grown by ``instance_box_margin``); ``both`` keeps
        pixels meeting both. Arguments as :meth:`render_relevance`.
        """
        qc = self.config.query
        relevance, samples, level = self._render(text, pose, intrinsics, size, depth)
        if qc.segment_rule == "threshold":
            return segment_mask(relevance, level)
        hits = self.query(text, top_k=1)
        box = None
        if hits:
            m = float(qc.instance_box_margin)
            box = (hits[0].extent_min - m, hits[0].extent_max + m)
        return segment_mask(relevance, level, qc.segment_rule, samples.surface, box)

    def _render(
        self,
        text: str,
        pose: np.ndarray,
        intrinsics: Intrinsics | np.ndarray,
        size: tuple[int, int] | None,
        depth: np.ndarray | None,
    ) -> tuple[np.ndarray, RelevanceSamples, float]:
        K, width, height = _view(intrinsics, size)
        pose = check_pose(pose, "pose")
        feature = self.text.encode(text)
        if depth is not None:
            if not isinstance(depth, np.ndarray) or not np.issubdtype(depth.dtype, np.floating):
                got = f"{depth.dtype} array" if isinstance(depth, np.ndarray) else type(depth).__name__
                raise TypeError(f"depth: expected a float (H, W) array of meters, got {got}")
            depth = depth.astype(np.float32, copy=False)
            if depth.shape != (height, width):
                raise ValueError(f"depth: expected shape ({height}, {width}) of the view, got {depth.shape}")
        source = self.config.query.render_source
        if source == "auto":
            source = "depth" if depth is not None else ("field" if self.trainer is not None else "voxels")
        with self._lock:
            if source == "depth":
                if depth is None:
                    raise ValueError("depth: render_source 'depth' needs a depth image")
                samples = samples_from_depth(depth, pose, K)
            else:
                if source == "field" and self.trainer is None:
                    raise ValueError("render_source: 'field' needs config.field.enabled = True")
                key = (source, pose.tobytes(), K.tobytes(), width, height, self.frames_added)
                if self._view_cache is not None and self._view_cache[0] == key:
                    samples = self._view_cache[1]
                elif source == "field":
                    samples = samples_from_field(self.trainer, pose, K, width, height)
                else:
                    samples = samples_from_voxels(self.map, pose, K, width, height, self.config.core.depth_max)
                self._view_cache = (key, samples)  # queries of one view (same map state) render once
            leaf_ids, rel, observed = leaf_relevance(self.map, feature, self.text.negative_features)
            relevance = composite_relevance(self.map, samples, leaf_ids, rel, observed)
        qc = self.config.query
        level = adaptive_threshold(rel, observed, qc.segment_floor, qc.segment_ratio)
        return relevance, samples, level

    # ------------------------------------------------------------------ inspection

    def instances(self) -> list[dict[str, Any]]:
        """All instances of the retrieval map as JSON-able dicts (id, centroid, extents, points, frames)."""
        with self._lock:
            table = self.map.instances()
        out = []
        for i in range(len(table["ids"])):
            out.append(
                {
                    "id": int(table["ids"][i]),
                    "centroid": [float(x) for x in table["centroids"][i]],
                    "extent_min": [float(x) for x in table["extent_min"][i]],
                    "extent_max": [float(x) for x in table["extent_max"][i]],
                    "point_count": int(table["point_counts"][i]),
                    "observations": int(table["observations"][i]),
                    "first_frame": int(table["first_frame"][i]),
                    "last_frame": int(table["last_frame"][i]),
                }
            )
        return out

    def leaf_snapshot(self, *, colors: bool = False) -> LeafSnapshot:
        """The leaf voxels (ids, centers, sizes), optionally their field colors, and the instance table, read together.

        Everything is read under the mapper's lock, so the parts agree with each other even while frames are being
        added from another thread (integration splits leaves and merges instances).

        Args:
            colors: Also evaluate the field's color at each leaf center (:meth:`field_colors`; None without a field).

        Returns:
            The snapshot.

        Example:
            >>> snap = mapper.leaf_snapshot(colors=True)  # doctest: +SKIP
            >>> snap.centers.shape, snap.colors.dtype  # doctest: +SKIP
            ((2319, 3), dtype('uint8'))
        """
        with self._lock:
            leaf_ids = np.asarray(self.map.leaf_ids(), np.int64)
            if leaf_ids.size:
                all_centers, all_sizes, *_ = self.map.nodes()
                centers = np.asarray(all_centers[leaf_ids], np.float32)
                sizes = np.asarray(all_sizes[leaf_ids], np.float32)
            else:
                centers, sizes = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
            rgb = self.field_colors(centers) if colors and self.trainer is not None else None
            return LeafSnapshot(leaf_ids, centers, sizes, rgb, dict(self.map.instances()))

    def field_colors(self, points: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """The neural field's color at world points (chunked, no gradients, under the mapper's lock).

        Args:
            points: ``(N, 3)`` world points.
            chunk: Points per field evaluation.

        Returns:
            ``(N, 3)`` RGB uint8 (black outside allocated voxels).

        Raises:
            RuntimeError: The field is disabled.
            ValueError: ``chunk`` < 1.
        """
        if self.trainer is None:
            raise RuntimeError("field_colors: the field is disabled (config.field.enabled = False)")
        if chunk < 1:
            raise ValueError(f"chunk: expected >= 1, got {chunk}")
        import torch

        p = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        out = np.zeros((p.shape[0], 3), np.float32)
        with self._lock, torch.no_grad():
            for start in range(0, p.shape[0], chunk):
                _, color = self.trainer.field(torch.from_numpy(p[start : start + chunk]))
                out[start : start + chunk] = color.cpu().numpy()
        return np.clip(np.round(out * 255.0), 0, 255).astype(np.uint8)

    def summary(self) -> dict[str, Any]:
        """Run totals: frames, semantic frames, the schedule's decisions, fps, stage seconds, map sizes, simulation.

        ``simulated_features`` says whether the language features are simulated from ground truth.
        ``perception``: ``schedule``, ``when_busy``, ``decisions`` (frames by reason, this session), ``replaced``
        (waiting frames a newer one replaced), ``max_lag`` and ``lag_waits`` (frames whose ``add_frame`` waited for
        perception to catch up), ``pending`` (frames submitted and not integrated yet), ``executor``
        (``thread`` or ``ray``) and the executors' counters (:meth:`perception_counters`).
        """
        pc = self.config.perception
        return {
            "frames": self.frames_added,
            "semantic_frames": self.semantic_frames,
            "perception": {
                "schedule": pc.schedule,
                "when_busy": pc.when_busy,
                "decisions": dict(sorted(self.decisions.items())),
                "replaced": self.replaced,
                "max_lag": pc.max_lag,
                "lag_waits": self.lag_waits,
                "pending": len(self._pending),
                "executor": pc.executor,
                **self.perception_counters(),
            },
            "fps": self.fps,
            "seconds": dict(self.totals),
            "base_voxels": int(self.map.num_base_voxels),
            "leaves": int(self.map.num_leaves),
            "instances": int(self.map.num_instances),
            "segmenter": getattr(self.segmenter, "name", type(self.segmenter).__name__),
            "embedder": getattr(self.embedder, "name", type(self.embedder).__name__),
            "simulated_features": self.simulated,
        }

    def mesh(self) -> Any:
        """Marching-cubes mesh of the field (:class:`o2vmap.field.Mesh`).

        Raises:
            RuntimeError: The field is disabled.
        """
        if self.trainer is None:
            raise RuntimeError("mesh: the field is disabled (config.field.enabled = False)")
        from o2vmap.field.mesh import extract_mesh

        with self._lock:
            return extract_mesh(self.trainer.field)

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        """The mapper's state as plain data: what :meth:`from_state` needs to continue or query the map.

        Pending background perception is integrated first (:meth:`flush`); the rest is read under the mapper's
        lock, so the parts agree with each other, and is a snapshot (frames added later do not change it). The
        config, the perception models and the class names are not part of it (give them to :meth:`from_state`).

        Returns:
            ``map``: the core map as ``bytes`` (its own versioned, checksummed format, :meth:`VoxelMap.to_bytes`);
            ``trainer``: :meth:`o2vmap.field.trainer.FieldTrainer.state_dict` (None without a field);
            ``frames_added``, ``semantic_frames``: ints; ``totals``: seconds per stage (floats); ``schedule``: the
            perception schedule's memory as JSON-able data (``last_perceived``: the position of the last
            perceived frame or None; ``distance`` / ``cosine``: what the perceived frames saw per base voxel,
            :meth:`o2vmap.semantic.schedule.Coverage.to_state`), so that a resumed run decides as the
            uninterrupted one would.
        """
        self.flush()
        with self._lock:
            return {
                "map": self.map.to_bytes(),
                "trainer": None if self.trainer is None else self.trainer.state_dict(),
                "frames_added": int(self.frames_added),
                "semantic_frames": int(self.semantic_frames),
                "totals": {str(k): float(v) for k, v in self.totals.items()},
                "schedule": {"last_perceived": self._last_submitted, **self._seen_coverage().to_state()},
            }

    @classmethod
    def from_state(
        cls,
        config: MapperConfig,
        state: Mapping[str, Any],
        *,
        segmenter: Segmenter | None = None,
        embedder: Embedder | None = None,
        classes: Mapping[int, str] | None = None,
    ) -> Mapper:
        """A mapper continuing from a :meth:`state_dict`: its map and field are built once, from the state.

        Args:
            config: The settings the state was made with (its ``field`` part must match the saved field).
            state: What :meth:`state_dict` returned; ``map`` may also be a ``VoxelMap``, which the mapper takes
                over (not copied), and ``trainer`` a function of no argument returning the field's state, called
                when the field is first used (:attr:`trainer`).
            segmenter: A segmenter to use instead of building ``config.perception.segmenter``.
            embedder: An embedder to use instead of building ``config.perception.embedder`` (its ``dim`` must be
                the map's ``feature_dim``).
            classes: Class name per ground-truth instance id (see :class:`Mapper`).

        Returns:
            The mapper, with the saved counters (``frames_added``, ...).

        Raises:
            MapperStateError: A missing or malformed part, a map that does not decode, a feature size other than
                the embedder's, or a field state that does not fit ``config.field`` (``key`` names the part).

        Example:
            >>> state = mapper.state_dict()  # doctest: +SKIP
            >>> again = Mapper.from_state(mapper.config, state)  # doctest: +SKIP
            >>> again.query("mug")[0].id == mapper.query("mug")[0].id  # doctest: +SKIP
            True
        """
        return cls(config, segmenter=segmenter, embedder=embedder, classes=classes, state=state)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Replace the map, the field and the counters by those of a :meth:`state_dict` (same config).

        Perception still pending for frames of the replaced state is dropped. :meth:`from_state` builds a mapper
        from a state without building an empty map and field first.

        Raises:
            MapperStateError: As :meth:`from_state`; the mapper is unchanged then.
        """
        checked = _State(state)
        voxel_map, trainer = _map_and_trainer(self.config, int(self.embedder.dim), checked)
        with self._lock:
            for pending in self._pending:
                pending.future.cancel()
            self._pending.clear()
            self.map, self.trainer = voxel_map, trainer
            self._set_counters(checked)
            self.last_frame = None
            self._view_cache = None

    def _set_counters(self, state: _State) -> None:
        self.frames_added = state.frames_added
        self.semantic_frames = state.semantic_frames
        self.totals = dict(state.totals)
        if state.coverage is not None:
            self._coverage, self._last_submitted = state.coverage, state.last_perceived
        else:  # a state from before the schedule: gaps count from where it was saved, what it saw from its map
            self._coverage = None  # Coverage.from_map on first use
            self._last_submitted = self.frames_added - 1 if self.semantic_frames else None


class MapperStateError(ValueError):
    """A mapper state (:meth:`Mapper.state_dict`) that is malformed or does not fit the config.

    Attributes:
        key: The part of the state at fault: ``map``, ``trainer``, ``frames_added``, ``semantic_frames``,
            ``totals``, ``schedule`` or ``state`` (the whole).
    """

    def __init__(self, key: str, message: str) -> None:
        """Name the part (``key``) and say what is wrong with it."""
        super().__init__(f"state[{key!r}]: {message}" if key != "state" else f"state: {message}")
        self.key = key


class _State:
    """A checked :meth:`Mapper.state_dict` (types and ranges of every part; the map and field not decoded yet)."""

    def __init__(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping):
            raise MapperStateError("state", f"expected a dict (Mapper.state_dict()), got {type(state).__name__}")
        for key in ("map", "frames_added"):
            if key not in state:
                raise MapperStateError(key, "missing")
        self.map = state["map"]
        if not isinstance(self.map, (bytes, bytearray, memoryview, _core.VoxelMap)):
            raise MapperStateError("map", f"expected the core map's bytes or a VoxelMap, got {type(self.map).__name__}")
        self.trainer = state.get("trainer")
        if self.trainer is not None and not isinstance(self.trainer, Mapping) and not callable(self.trainer):
            raise MapperStateError(
                "trainer", f"expected a dict, a loader returning one, or None, got {type(self.trainer).__name__}"
            )
        self.frames_added = _count(state, "frames_added")
        self.semantic_frames = _count(state, "semantic_frames") if "semantic_frames" in state else 0
        if self.semantic_frames > self.frames_added:
            raise MapperStateError(
                "semantic_frames", f"{self.semantic_frames} semantic frames of {self.frames_added} frames added"
            )
        totals = state.get("totals", {})
        if not isinstance(totals, Mapping) or not all(
            isinstance(k, str) and _finite_number(v) for k, v in totals.items()
        ):
            raise MapperStateError("totals", f"expected seconds per stage (str -> finite number), got {totals!r}")
        self.totals = {k: float(v) for k, v in totals.items()}
        self.coverage: Coverage | None = None  # None: a state from before the schedule (rebuilt from the map)
        self.last_perceived: int | None = None
        schedule = state.get("schedule")
        if schedule is not None:
            if not isinstance(schedule, Mapping):
                raise MapperStateError("schedule", f"expected a dict or None, got {type(schedule).__name__}")
            last = schedule.get("last_perceived")
            if last is not None and (
                isinstance(last, bool) or not isinstance(last, (int, np.integer)) or not 0 <= last < self.frames_added
            ):
                raise MapperStateError(
                    "schedule", f"last_perceived: expected None or 0 <= n < frames_added, got {last!r}"
                )
            try:
                self.coverage = Coverage.from_state(schedule)
            except ValueError as exc:
                raise MapperStateError("schedule", str(exc)) from None
            self.last_perceived = None if last is None else int(last)


def _count(state: Mapping[str, Any], key: str) -> int:
    value = state[key]
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise MapperStateError(key, f"expected an integer >= 0, got {value!r}")
    return int(value)


def _finite_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.number)) and bool(np.isfinite(value))


def _map_and_trainer(config: MapperConfig, feature_dim: int, state: _State | None) -> tuple[Any, Any]:
    """The core map and the field trainer (None when the field is off): new and empty, or built from ``state``."""
    if state is None:
        voxel_map = _core.VoxelMap(feature_dim=feature_dim, **config.core_kwargs())
    elif isinstance(state.map, _core.VoxelMap):
        voxel_map = state.map
    else:
        try:
            voxel_map = _core.VoxelMap.from_bytes(bytes(state.map))
        except ValueError as exc:  # O2vFormatError
            raise MapperStateError("map", f"cannot decode the core map: {exc}") from exc
    if state is not None:
        # the budget is a setting of this run, not part of the map's file: apply the config's to a loaded map
        voxel_map.set_budget(config.core.max_leaves or 0, config.core.max_feature_bytes or 0)
        saved_dim = int(voxel_map.config.get("feature_dim", feature_dim))
        if saved_dim != feature_dim:
            raise MapperStateError("map", f"feature_dim {saved_dim} differs from the embedder's {feature_dim}")
    if not config.field.enabled:
        if state is not None and state.trainer is not None:
            raise MapperStateError("trainer", "the state has a field but config.field.enabled is False")
        return voxel_map, None
    if state is not None and state.trainer is None:
        raise MapperStateError("trainer", "config.field.enabled is True but the state has no field")
    if state is not None and callable(state.trainer):
        return voxel_map, _DeferredTrainer(voxel_map, config, state.trainer)
    return voxel_map, _build_trainer(voxel_map, config, None if state is None else state.trainer)


def _torch_threads(config: MapperConfig) -> None:
    """Give torch ``config.num_threads`` threads (imports torch; nothing when it is 0)."""
    if config.num_threads:
        import torch

        torch.set_num_threads(int(config.num_threads))


def _build_trainer(voxel_map: Any, config: MapperConfig, saved: Mapping[str, Any] | None) -> Any:
    """A field trainer on ``voxel_map``: new, or loaded from a saved state."""
    from o2vmap.field.trainer import FieldTrainer

    _torch_threads(config)

    trainer = FieldTrainer(voxel_map, config.field)
    if saved is not None:
        try:
            trainer.load_state_dict(saved)
        except ValueError as exc:
            raise MapperStateError("trainer", str(exc)) from exc
    return trainer


class _DeferredTrainer:
    """A field not built yet: its state comes from ``loader()`` when :attr:`Mapper.trainer` is first used."""

    def __init__(self, voxel_map: Any, config: MapperConfig, loader: Any) -> None:
        self.voxel_map, self.config, self.loader = voxel_map, config, loader

    def build(self) -> Any:
        saved = self.loader()
        if not isinstance(saved, Mapping):
            raise MapperStateError("trainer", f"the field loader gave a {type(saved).__name__}, expected a dict")
        return _build_trainer(self.voxel_map, self.config, saved)


def _view(intrinsics: Intrinsics | np.ndarray, size: tuple[int, int] | None) -> tuple[np.ndarray, int, int]:
    """``(K, width, height)`` of a view from intrinsics and an optional ``(W, H)``, checked by the geometry rule."""
    if size is not None:
        if len(size) != 2 or int(size[0]) <= 0 or int(size[1]) <= 0:
            raise ValueError(f"size: expected (W, H) with positive values, got {size}")
        width, height = int(size[0]), int(size[1])
    if isinstance(intrinsics, Intrinsics):
        if size is not None and (width, height) != (intrinsics.width, intrinsics.height):
            intrinsics = intrinsics.resized(width, height)
        return intrinsics.check("intrinsics"), intrinsics.width, intrinsics.height
    if size is None:
        raise ValueError("size: required (W, H) when intrinsics is a matrix")
    return check_intrinsics(intrinsics, width, height, "intrinsics"), width, height
