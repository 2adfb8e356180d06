"""The Ray actor of the perception pool: loads a segmenter and an embedder once, then perceives frames one at a time.

The class is plain Python; :class:`~o2vmap.executors.ray_pool.RayPerceptionExecutor` makes it a Ray actor with
its resources (``ray.remote(PerceptionActor).options(...)``). It runs in its own process (on any node of the
cluster), so it builds its models there: from the config's backend settings (``perception.segmenter`` /
``segmenters.<name>``, ``embedder`` / ``embedders.<name>``), or, for a model the caller injected into the mapper, from
a pickled copy of that object.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from typing import Any

import numpy as np

from o2vmap.semantic.integrate import SemanticObservation
from o2vmap.semantic.perceive import perceive


class PerceptionActor:
    """One worker of the pool: its own segmenter and embedder, and :func:`~o2vmap.semantic.perceive.perceive`."""

    def __init__(
        self,
        perception: Any,
        classes: Mapping[int, str],
        num_threads: int,
        segmenter: Any = None,
        embedder: Any = None,
    ) -> None:
        """Build (or take) the models.

        Args:
            perception: The mapper's :class:`~o2vmap.config.PerceptionConfig` (backends and their settings,
                ``max_side``, ``min_mask_area``).
            classes: Class name per ground-truth instance id (the ``oracle`` embedder).
            num_threads: torch threads (0: keep the default Ray gives an actor, ``OMP_NUM_THREADS`` = its CPUs).
            segmenter: An unpickled injected segmenter, or None to build ``perception.segmenter``.
            embedder: An unpickled injected embedder, or None to build ``perception.embedder``.
        """
        if num_threads:
            import torch

            torch.set_num_threads(int(num_threads))
        if segmenter is None:
            from o2vmap.perception.registry import build_segmenter

            segmenter = build_segmenter(perception.segmenter, perception.segmenters)
        if embedder is None:
            from o2vmap.perception.registry import build_embedder

            embedder = build_embedder(perception.embedder, perception.embedders)
        self.segmenter = segmenter
        self.embedder = embedder
        self.classes = {int(k): str(v) for k, v in classes.items()}
        self.max_side = int(perception.max_side)
        self.min_mask_area = float(perception.min_mask_area)

    def describe(self) -> dict[str, Any]:
        """Who this actor is: ``pid``, ``host``, the backends' ``segmenter`` / ``embedder`` names and ``dim``."""
        return {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "segmenter": str(getattr(self.segmenter, "name", type(self.segmenter).__name__)),
            "embedder": str(getattr(self.embedder, "name", type(self.embedder).__name__)),
            "dim": int(self.embedder.dim),
        }

    def pid(self) -> int:
        """The actor's process id (to kill it in a test, as an out-of-memory killer would)."""
        return os.getpid()

    def perceive(self, rgb: np.ndarray, instances: np.ndarray | None) -> SemanticObservation:
        """Masks and features of one image, exactly as the mapper's own perception computes them."""
        return perceive(
            rgb,
            self.segmenter,
            self.embedder,
            instances=instances,
            classes=self.classes,
            max_side=self.max_side,
            min_mask_area=self.min_mask_area,
        )
