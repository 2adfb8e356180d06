"""Perception on a pool of Ray actors (``perception.executor = "ray"``; settings in ``perception.ray``).

Each actor (:class:`~o2vmap.executors.ray_actor.PerceptionActor`, in its own process on any node of the cluster)
loads its segmenter and embedder once. :meth:`RayPerceptionExecutor.submit` queues a frame and hands it to the
first free actor; a watcher thread collects finished frames and resolves their futures. The mapper integrates the
results in frame order, so which actor perceived a frame, and when, does not change the map.

Failures:

- an actor that dies with a frame (its process killed, out of memory, its node lost) is replaced by a new actor
  and the frame is sent again, first in line; after ``1 + ray.max_retries`` deaths with the same frame it is given
  up: its future resolves to None and it is counted (``skipped``, ``skipped_frames``), so it is neither lost
  silently nor integrated twice (a dead actor's call never delivers a result);
- perception's own error for a frame (a bad frame, a backend bug) is the frame's future's exception, as with the
  thread executor; no retry;
- when actors die again and again without a frame finishing (``4 x actors x (1 + max_retries)`` deaths in a row,
  e.g. a model that no longer fits the node's memory), the pool stops and every waiting frame gets the error.

Backpressure: at most ``ray.max_in_flight`` frames (default two per actor) are queued or running; :meth:`submit`
waits for one to finish before it takes another.

Models the caller injected into the mapper are pickled (Ray's cloudpickle) and each actor gets a copy. An object
that cannot be pickled (e.g. a segmenter holding an onnxruntime session, as the built-in ``mobilesam`` does) is
refused when the pool starts, with a ``TypeError`` that says so: let the actors build that model from the config
(do not inject it) or use ``perception.executor = "thread"``.

:meth:`RayPerceptionExecutor.shutdown` kills the actors and drops this pool's use of the Ray connection; the last
user closes a connection o2vmap made, which stops a local cluster o2vmap started
(:mod:`o2vmap.executors.ray_cluster`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.datasets.frame import Frame
from o2vmap.executors import ray_cluster
from o2vmap.executors.base import ExecutorCounters, PerceptionExecutor
from o2vmap.executors.ray_actor import PerceptionActor
from o2vmap.semantic.integrate import SemanticObservation

_POLL_SECONDS = 0.02
"""Longest time a frame handed to an actor waits before the watcher also watches it."""


@dataclass
class _Item:
    """A submitted frame: what the actor needs, its future and how many actors died with it."""

    index: int
    rgb: np.ndarray
    instances: np.ndarray | None
    future: Future[SemanticObservation | None]
    attempts: int = 0
    started: bool = False


class RayPerceptionExecutor(PerceptionExecutor):
    """A pool of Ray actors perceiving frames (see the module docstring).

    Example:
        >>> config = MapperConfig.preset("cpu")  # doctest: +SKIP
        >>> config.perception.ray.actors = 2  # doctest: +SKIP
        >>> pool = RayPerceptionExecutor(config.perception, classes={}, num_threads=1)  # doctest: +SKIP
        >>> observation = pool.submit(frame).result()  # doctest: +SKIP
        >>> pool.shutdown()  # doctest: +SKIP
    """

    name = "ray"

    def __init__(
        self,
        perception: Any,
        *,
        classes: Mapping[int, str],
        num_threads: int = 0,
        segmenter: Any = None,
        embedder: Any = None,
        expect_embedder: tuple[str, int] | None = None,
    ) -> None:
        """Connect to Ray, start the actors and wait until each has loaded its models.

        Args:
            perception: The :class:`~o2vmap.config.PerceptionConfig` (its ``ray`` settings, backends,
                ``max_side``, ``min_mask_area``).
            classes: Class name per ground-truth instance id (the ``oracle`` embedder).
            num_threads: torch threads in each actor (0: Ray's default, the actor's CPUs).
            segmenter: An injected segmenter to copy to every actor (None: each builds ``perception.segmenter``).
            embedder: An injected embedder to copy to every actor (None: each builds ``perception.embedder``).
            expect_embedder: ``(name, dim)`` of the mapper's own embedder: the actors' must match (the ``auto``
                embedder could choose otherwise on another node).

        Raises:
            TypeError: An injected model cannot be pickled (the message names it and says what to do).
            ValueError: The local cluster has fewer CPUs / GPUs than the actors ask for, or the actors' embedder
                differs from ``expect_embedder`` (the messages name the settings).
            TimeoutError: The actors were not ready within ``perception.ray.start_timeout`` seconds.
            RuntimeError: An actor failed to build its models (the message has the actor's error).
            ImportError: Ray is not installed.
        """
        self._settings = perception.ray
        self._ray = ray_cluster.import_ray()
        self._connection = ray_cluster.acquire(self._settings.address)
        self._actors: list[Any] = []
        self._counters = ExecutorCounters()
        self._cond = threading.Condition()
        self._queue: deque[_Item] = deque()
        self._running: dict[Any, tuple[int, _Item]] = {}
        self._idle: list[int] = []
        self._closed = False
        self._broken: BaseException | None = None
        self._deaths_in_a_row = 0
        self._watcher: threading.Thread | None = None
        try:
            self._check_resources()
            shipped = [self._ship(model, what) for model, what in ((segmenter, "segmenter"), (embedder, "embedder"))]
            self._actor_class = self._ray.remote(PerceptionActor).options(
                num_cpus=float(self._settings.num_cpus),
                num_gpus=float(self._settings.num_gpus),
                max_restarts=0,  # replaced by this pool, which counts it
                max_task_retries=0,
                max_concurrency=2,  # pid() answers while a frame runs; the pool gives an actor one frame at a time
            )
            self._actor_args = (perception, dict(classes), int(num_threads), *shipped)
            self._actors = [self._actor_class.remote(*self._actor_args) for _ in range(self._settings.actors)]
            self.actor_info = self._wait_ready(expect_embedder)
        except BaseException:
            self._kill_actors()
            ray_cluster.release()
            raise
        self._idle = list(range(len(self._actors)))
        self._watcher = threading.Thread(target=self._watch, name="o2vmap-ray-perception", daemon=True)
        self._watcher.start()

    # ------------------------------------------------------------------ start

    def _check_resources(self) -> None:
        """On a local cluster o2vmap started, refuse actors that could never be placed (they would wait forever)."""
        if not self._connection.started_local:
            return  # a real cluster may add nodes; start_timeout bounds the wait
        total = self._ray.cluster_resources()
        n = self._settings.actors
        for key, per_actor in (("CPU", self._settings.num_cpus), ("GPU", self._settings.num_gpus)):
            have = float(total.get(key, 0.0))
            if per_actor * n > have + 1e-9:
                setting = "num_cpus" if key == "CPU" else "num_gpus"
                raise ValueError(
                    f"perception.ray.actors, perception.ray.{setting}: {n} actors x {per_actor:g} {key} = "
                    f"{per_actor * n:g} {key}, but the local Ray cluster has {have:g}; ask for fewer actors or less "
                    "per actor, or join a larger cluster (perception.ray.address)"
                )

    def _ship(self, model: Any, what: str) -> Any:
        """An object reference of an injected model for the actors (None stays None: the actors build it)."""
        if model is None:
            return None
        try:
            return self._ray.put(model)
        except Exception as exc:
            raise TypeError(
                f"perception.executor='ray': the injected {what} ({type(model).__name__}) cannot be sent to the Ray "
                f"actors, it does not pickle ({type(exc).__name__}: {_first_line(exc)}); let each actor build it from "
                f"the config (do not pass {what}= to the Mapper) or use perception.executor='thread'"
            ) from exc

    def _wait_ready(self, expect_embedder: tuple[str, int] | None) -> list[dict[str, Any]]:
        """Wait for every actor's models; check their embedder against the mapper's."""
        ray = self._ray
        timeout = float(self._settings.start_timeout)
        try:
            infos = ray.get([a.describe.remote() for a in self._actors], timeout=timeout)
        except ray.exceptions.GetTimeoutError as exc:
            raise TimeoutError(
                f"perception.ray.start_timeout: the {len(self._actors)} perception actors were not ready after "
                f"{timeout:g} s (each asks {self._settings.num_cpus:g} CPU and {self._settings.num_gpus:g} GPU; "
                f"the cluster has {ray.cluster_resources()})"
            ) from exc
        except ray.exceptions.RayError as exc:
            raise RuntimeError(f"perception actors failed to start: {_first_line(exc)}") from exc
        if expect_embedder is not None:
            name, dim = expect_embedder
            for info in infos:
                if (info["embedder"], info["dim"]) != (name, dim):
                    raise ValueError(
                        f"perception.embedder: a Ray actor on {info['host']} built the {info['embedder']} embedder "
                        f"(dim {info['dim']}) but the mapper's is {name} (dim {dim}); name one embedder explicitly "
                        "(auto chooses by the weights found on each node)"
                    )
        return list(infos)

    # ------------------------------------------------------------------ frames

    def submit(self, frame: Frame) -> Future[SemanticObservation | None]:
        """Queue a frame for the first free actor, after waiting while ``max_in_flight`` frames are in flight.

        Raises:
            RuntimeError: The pool was shut down or has stopped (its actors kept dying; the message says why).
        """
        future: Future[SemanticObservation | None] = Future()
        item = _Item(int(frame.index), frame.rgb, frame.instances, future)
        limit = self.limit
        with self._cond:
            while not self._closed and self._broken is None and len(self._queue) + len(self._running) >= limit:
                self._cond.wait()
            if self._broken is not None:
                raise RuntimeError(f"perception on Ray stopped: {self._broken}") from self._broken
            if self._closed:
                raise RuntimeError("perception executor: submit after shutdown")
            self._counters.submitted += 1
            self._queue.append(item)
            self._dispatch()
        return future

    def _dispatch(self) -> None:
        """Hand queued frames to idle actors (under the lock)."""
        while self._idle and self._queue:
            item = self._queue.popleft()
            if not item.started:
                if not item.future.set_running_or_notify_cancel():
                    continue  # cancelled by the caller before it ran: dropped
                item.started = True
            slot = self._idle.pop(0)
            ref = self._actors[slot].perceive.remote(item.rgb, item.instances)
            self._running[ref] = (slot, item)
        self._cond.notify_all()

    def _watch(self) -> None:
        """Collect finished frames until shutdown (the watcher thread)."""
        ray = self._ray
        while True:
            with self._cond:
                while not self._closed and not self._running:
                    self._cond.wait()
                if self._closed:
                    return
                refs = list(self._running)
            try:
                ready, _ = ray.wait(refs, num_returns=1, timeout=_POLL_SECONDS)
            except Exception as exc:  # the connection is gone (the cluster stopped under us)
                self._stop(RuntimeError(f"lost the Ray cluster: {_first_line(exc)}"))
                return
            for ref in ready:
                self._collect(ref)

    def _collect(self, ref: Any) -> None:
        """Resolve one finished call: the observation, perception's error, or a dead actor (retry or skip)."""
        ray = self._ray
        result: Any = None
        error: BaseException | None = None
        died: BaseException | None = None
        try:
            result = ray.get(ref)
        except _worker_failures(ray) as exc:
            died = exc
        except Exception as exc:  # perception's own error for this frame: Ray wraps it in a RayTaskError
            cause = getattr(exc, "cause", None)
            error = cause if isinstance(cause, Exception) else exc
        with self._cond:
            entry = self._running.pop(ref, None)
            if entry is None or self._closed:
                return
            slot, item = entry
            if died is None:
                self._deaths_in_a_row = 0
                self._idle.append(slot)
                self._counters.completed += 1
                _resolve(item.future, result, error)
            else:
                self._replace(slot)
                self._deaths_in_a_row += 1
                item.attempts += 1
                if item.attempts > self._settings.max_retries:
                    self._counters.skipped += 1
                    self._counters.skipped_frames.append(item.index)
                    _resolve(item.future, None, None)
                else:
                    self._counters.retries += 1
                    self._queue.appendleft(item)
                limit = 4 * len(self._actors) * (1 + self._settings.max_retries)
                if self._deaths_in_a_row >= limit:
                    self._broken = RuntimeError(
                        f"{self._deaths_in_a_row} perception actor deaths in a row without a finished frame; "
                        f"the last: {_first_line(died)}"
                    )
            if self._broken is None:
                self._dispatch()
        if self._broken is not None:
            self._stop(self._broken)

    def _replace(self, slot: int) -> None:
        """Kill what is left of the actor in ``slot`` and start a new one there (under the lock)."""
        try:
            self._ray.kill(self._actors[slot], no_restart=True)
        except Exception:  # already gone
            pass
        self._actors[slot] = self._actor_class.remote(*self._actor_args)
        self._counters.restarts += 1
        self._idle.append(slot)  # its first frame waits for its models

    def _stop(self, error: BaseException) -> None:
        """Fail every waiting frame with ``error`` (the pool cannot go on)."""
        with self._cond:
            self._broken = self._broken or error
            items = list(self._queue) + [item for _, item in self._running.values()]
            self._queue.clear()
            self._running.clear()
            self._cond.notify_all()
        for item in items:
            if item.future.done():
                continue
            if item.started:
                item.future.set_exception(error)
            else:
                item.future.cancel()

    # ------------------------------------------------------------------ end

    def shutdown(self) -> None:
        """Drop unfinished frames (their futures cancelled or failed), kill the actors, release Ray. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            items = list(self._queue) + [item for _, item in self._running.values()]
            self._queue.clear()
            self._running.clear()
            self._cond.notify_all()
        for item in items:
            if not item.future.done() and not item.future.cancel():
                item.future.set_exception(RuntimeError("perception executor shut down before the frame was perceived"))
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(timeout=10)
        self._kill_actors()
        ray_cluster.release()

    def _kill_actors(self) -> None:
        for actor in self._actors:
            try:
                self._ray.kill(actor, no_restart=True)
            except Exception:  # already dead, or the connection is gone
                pass
        self._actors = []

    def actor_pids(self, timeout: float = 30.0) -> list[int]:
        """The process id of each actor now (answered while it perceives a frame; a new actor answers once built).

        Raises:
            TimeoutError: An actor did not answer within ``timeout`` seconds.
        """
        with self._cond:
            actors = list(self._actors)
        try:
            return [int(p) for p in self._ray.get([a.pid.remote() for a in actors], timeout=timeout)]
        except self._ray.exceptions.GetTimeoutError as exc:
            raise TimeoutError(f"the perception actors did not say their pids within {timeout:g} s") from exc

    @property
    def counters(self) -> ExecutorCounters:
        """A copy of the counters so far."""
        with self._cond:
            c = self._counters
            return ExecutorCounters(c.submitted, c.completed, c.retries, c.restarts, c.skipped, list(c.skipped_frames))

    @property
    def in_flight(self) -> int:
        """Frames queued for an actor or running on one."""
        with self._cond:
            return len(self._queue) + len(self._running)

    @property
    def capacity(self) -> int:
        """The actors (each perceives one frame at a time)."""
        return int(self._settings.actors)

    @property
    def limit(self) -> int:
        """``ray.max_in_flight`` (two per actor when unset)."""
        return int(self._settings.in_flight_limit())

    @property
    def connection(self) -> ray_cluster.Connection:
        """The Ray connection this pool uses (whether o2vmap started a local cluster, its address)."""
        return self._connection

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until no frame is in flight; returns False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._queue or self._running:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
        return True


def _worker_failures(ray: Any) -> tuple[type[BaseException], ...]:
    """The Ray errors that mean the actor (its process or node) died, not that perception failed."""
    ex = ray.exceptions
    names = ("RayActorError", "WorkerCrashedError", "OutOfMemoryError", "NodeDiedError", "LocalRayletDiedError")
    kinds = [getattr(ex, name) for name in names if hasattr(ex, name)]
    kinds.append(ex.ObjectLostError)
    return tuple(kinds)


def _resolve(future: Future[Any], result: Any, error: BaseException | None) -> None:
    if future.done():  # the caller gave up on it
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


def _first_line(exc: BaseException, limit: int = 300) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
