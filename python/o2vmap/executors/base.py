"""The interface every perception executor offers the mapper: ``submit(frame) -> Future``, ``shutdown()``, counters.

An executor perceives frames (segments and embeds them, :func:`o2vmap.semantic.perceive.perceive`) somewhere: in
the calling thread, in a worker thread (:class:`~o2vmap.executors.thread.ThreadPerceptionExecutor`) or on a pool of
Ray actors (:class:`~o2vmap.executors.ray_pool.RayPerceptionExecutor`). It says nothing about which frames are
perceived or when results are integrated: the mapper submits the frames it wants perceived and integrates the
futures' results in frame order.

A future resolves to the frame's :class:`~o2vmap.semantic.integrate.SemanticObservation`, to ``None`` when the
executor gave up on the frame (counted in :attr:`ExecutorCounters.skipped`; the Ray pool does so after a bounded
number of actor deaths), or to the exception perception raised for that frame (a bad frame, a backend error).
"""

from __future__ import annotations

import abc
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from typing import Any

from o2vmap.datasets.frame import Frame
from o2vmap.semantic.integrate import SemanticObservation


@dataclass
class ExecutorCounters:
    """What an executor did so far (summed over its lifetime)."""

    submitted: int = 0
    """Frames submitted."""
    completed: int = 0
    """Frames whose perception finished (an observation or perception's own error)."""
    retries: int = 0
    """Frames sent again after the worker that had them died."""
    restarts: int = 0
    """Workers replaced after they died."""
    skipped: int = 0
    """Frames given up after too many worker deaths (their future holds None)."""
    skipped_frames: list[int] = field(default_factory=list)
    """``Frame.index`` of each skipped frame, in the order they were given up."""

    def as_dict(self) -> dict[str, Any]:
        """The counters as plain JSON-able values."""
        return asdict(self)

    def add(self, other: ExecutorCounters) -> ExecutorCounters:
        """The sum of two counters (e.g. of an executor shut down and its successor)."""
        return ExecutorCounters(
            self.submitted + other.submitted,
            self.completed + other.completed,
            self.retries + other.retries,
            self.restarts + other.restarts,
            self.skipped + other.skipped,
            self.skipped_frames + other.skipped_frames,
        )


class PerceptionExecutor(abc.ABC):
    """Perceives submitted frames and hands the results back as futures (see the module docstring)."""

    name: str = "executor"
    """``thread`` or ``ray``."""

    @abc.abstractmethod
    def submit(self, frame: Frame) -> Future[SemanticObservation | None]:
        """Start perceiving a frame; waits first while :attr:`limit` frames are in flight (backpressure).

        Args:
            frame: A checked frame (the mapper checks it first).

        Returns:
            A future of the frame's observation (None: skipped, see :class:`ExecutorCounters`). Cancelling it before
            it runs drops the frame.

        Raises:
            RuntimeError: The executor was shut down, or has no worker left.
        """

    @abc.abstractmethod
    def shutdown(self) -> None:
        """Stop: frames not yet perceived are dropped (their futures cancelled), workers are stopped. Idempotent."""

    @property
    @abc.abstractmethod
    def counters(self) -> ExecutorCounters:
        """A copy of the counters so far."""

    @property
    @abc.abstractmethod
    def in_flight(self) -> int:
        """Frames submitted and not yet finished (queued for a worker or running)."""

    @property
    @abc.abstractmethod
    def capacity(self) -> int:
        """Frames it perceives at once (1 for the thread executor, the live actors for the Ray pool)."""

    @property
    def limit(self) -> int | None:
        """Most frames in flight before :meth:`submit` waits for one to finish; None: it never waits."""
        return None

    def busy(self) -> bool:
        """Whether a frame submitted now would wait for a free worker (every one of :attr:`capacity` is taken)."""
        return self.in_flight >= self.capacity
