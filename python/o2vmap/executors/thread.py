"""Perception in the calling thread or in one worker thread (the default executor, ``perception.executor = "thread"``)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from o2vmap.datasets.frame import Frame
from o2vmap.executors.base import ExecutorCounters, PerceptionExecutor
from o2vmap.semantic.integrate import SemanticObservation


class ThreadPerceptionExecutor(PerceptionExecutor):
    """Runs a perceive function inline (``background=False``) or in one worker thread (``background=True``).

    Inline, :meth:`submit` returns a finished future (perception's error, if any, is in it). With the worker,
    frames queue without bound (the mapper bounds them with ``perception.max_pending``) and run one at a time in
    submission order; torch and the core release the GIL, so on two cores perception overlaps the field's steps.
    The models are the caller's own objects: nothing is copied or shipped.

    Example:
        >>> executor = ThreadPerceptionExecutor(mapper_perceive, background=True)  # doctest: +SKIP
        >>> observation = executor.submit(frame).result()  # doctest: +SKIP
        >>> executor.shutdown()  # doctest: +SKIP
    """

    name = "thread"

    def __init__(self, perceive: Callable[[Frame], SemanticObservation], *, background: bool) -> None:
        """Wrap a perceive function.

        Args:
            perceive: Frame -> observation (e.g. the mapper's own, with its segmenter and embedder).
            background: Run it in one worker thread instead of the calling thread.
        """
        self._perceive = perceive
        self._background = bool(background)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._counters = ExecutorCounters()
        self._in_flight = 0
        self._closed = False

    def submit(self, frame: Frame) -> Future[SemanticObservation | None]:
        """Perceive the frame now (inline) or queue it for the worker thread (see the class docstring)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("perception executor: submit after shutdown")
            self._counters.submitted += 1
            self._in_flight += 1
        if not self._background:
            future: Future[SemanticObservation | None] = Future()
            future.set_running_or_notify_cancel()
            try:
                future.set_result(self._perceive(frame))
            except Exception as exc:  # the frame's own error, raised where its result is read
                future.set_exception(exc)
            finally:
                self._finished()
            return future
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="o2vmap-perception")
        future = self._pool.submit(self._perceive, frame)
        future.add_done_callback(lambda done: self._finished(cancelled=done.cancelled()))
        return future

    def _finished(self, cancelled: bool = False) -> None:
        with self._lock:
            self._in_flight -= 1
            if not cancelled:
                self._counters.completed += 1

    def shutdown(self) -> None:
        """Cancel queued frames and stop the worker thread (after the frame it is perceiving). Idempotent."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    @property
    def counters(self) -> ExecutorCounters:
        """A copy of the counters (no retries or skips: a thread does not die apart from the process)."""
        with self._lock:
            return ExecutorCounters(**self._counters.as_dict())

    @property
    def in_flight(self) -> int:
        """Frames submitted and not finished."""
        with self._lock:
            return self._in_flight

    @property
    def capacity(self) -> int:
        """One frame at a time."""
        return 1
