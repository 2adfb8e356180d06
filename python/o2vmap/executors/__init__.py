"""Where perception runs: the thread executor (default) or a pool of Ray actors, behind one small interface.

:class:`~o2vmap.executors.base.PerceptionExecutor`: ``submit(frame) -> Future``, ``shutdown()``, ``counters``
(retries, restarts, skipped frames), ``in_flight`` / ``capacity`` / ``limit`` / ``busy()``.
:func:`make_perception_executor` builds the one ``config.perception.executor`` names. The many-scene runner of
``o2vmap map`` / ``o2vmap eval`` (serially or as Ray tasks) is :mod:`o2vmap.executors.scenes`.

Ray is imported only by the Ray executor and the Ray scene runner (the ``ray`` extra).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from o2vmap.datasets.frame import Frame
from o2vmap.executors.base import ExecutorCounters, PerceptionExecutor
from o2vmap.executors.thread import ThreadPerceptionExecutor
from o2vmap.semantic.integrate import SemanticObservation

__all__ = [
    "ExecutorCounters",
    "PerceptionExecutor",
    "ThreadPerceptionExecutor",
    "make_perception_executor",
]


def make_perception_executor(
    config: Any,
    perceive: Callable[[Frame], SemanticObservation],
    *,
    classes: Mapping[int, str],
    segmenter: Any = None,
    embedder: Any = None,
    expect_embedder: tuple[str, int] | None = None,
) -> PerceptionExecutor:
    """The executor ``config.perception.executor`` names.

    Args:
        config: The :class:`~o2vmap.config.MapperConfig`.
        perceive: Frame -> observation with the caller's own models (the thread executor runs it).
        classes: Class name per ground-truth instance id (the Ray actors' ``oracle`` embedder).
        segmenter: An injected segmenter the Ray actors copy (None: they build ``perception.segmenter``).
        embedder: An injected embedder the Ray actors copy (None: they build ``perception.embedder``).
        expect_embedder: ``(name, dim)`` of the caller's embedder, which the Ray actors' must match.

    Returns:
        A :class:`~o2vmap.executors.thread.ThreadPerceptionExecutor` (inline, or one worker thread with
        ``perception.background``) or a :class:`~o2vmap.executors.ray_pool.RayPerceptionExecutor`.
    """
    pc = config.perception
    if pc.executor == "thread":
        return ThreadPerceptionExecutor(perceive, background=pc.background)
    if pc.executor == "ray":
        from o2vmap.executors.ray_pool import RayPerceptionExecutor

        return RayPerceptionExecutor(
            pc,
            classes=classes,
            num_threads=int(config.num_threads),
            segmenter=segmenter,
            embedder=embedder,
            expect_embedder=expect_embedder,
        )
    raise ValueError(f"perception.executor: expected 'thread' or 'ray', got {pc.executor!r}")
