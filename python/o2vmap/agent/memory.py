"""The agent's memory of a map: the instance annotations it learned, kept in the run folder and seen by queries.

:class:`AnnotationMemory` holds a run's annotations (:mod:`o2vmap.io.annotations`), embeds new texts with the map's
text encoder (the instance features' space), writes each addition to the run folder at once (atomically), and answers
a query with the fusion of :func:`o2vmap.semantic.annotations.fuse_annotations`.

A run whose annotations file cannot be used (unreadable, another format version, another embedder's embeddings) is
still served: its annotations are left out of queries, the file is never overwritten, and adding one raises
:class:`~o2vmap.io.annotations.AnnotationsError` with the reason (:attr:`AnnotationMemory.error`).
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.io.annotations import (
    Annotation,
    AnnotationsError,
    AnnotationSet,
    annotations_path,
    append_annotations,
    make_annotation,
    read_annotations,
)
from o2vmap.semantic.annotations import FusedHit, fuse_annotations, instance_hits

_LOG = logging.getLogger(__name__)


class AnnotationMemory:
    """The annotations of one mapper's instances (thread-safe).

    Example:
        >>> memory = AnnotationMemory.from_run(mapper, "runs/office")  # doctest: +SKIP
        >>> memory.add(3, "a world map on a wall display", pose)  # doctest: +SKIP
        >>> memory.query("world map", top_k=1)[0].id  # doctest: +SKIP
        3
    """

    def __init__(
        self,
        mapper: Any,
        annotations: AnnotationSet | None = None,
        *,
        run_dir: str | os.PathLike[str] | None = None,
        error: str | None = None,
    ) -> None:
        """Bind a mapper's annotations.

        Args:
            mapper: The :class:`~o2vmap.mapper.Mapper` (its ``text`` encoder, ``embedder``, ``query``, ``voxel_map``).
            annotations: What is known so far (default: none).
            run_dir: The run folder additions are written to; None: kept in memory only.
            error: Why the run's annotations file cannot be used (then nothing is written; see the module docstring).
        """
        self.mapper = mapper
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.error = error
        self._set = annotations if annotations is not None else AnnotationSet()
        self._lock = threading.Lock()
        self._arrays: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def from_run(cls, mapper: Any, run_dir: str | os.PathLike[str]) -> AnnotationMemory:
        """The annotations saved in a run folder (none when it has no file yet).

        A file that cannot be used is logged and left alone (see the module docstring); it does not stop the run
        from being served.
        """
        try:
            found = read_annotations(run_dir)
            embedder, dim = _embedder_of(mapper)
            if found.annotations and (found.embedder, found.feature_dim) != (embedder, dim):
                raise AnnotationsError(
                    f"{annotations_path(run_dir)}: embedded by {found.embedder!r} ({found.feature_dim}-d), but this "
                    f"run's embedder is {embedder!r} ({dim}-d)"
                )
        except AnnotationsError as exc:
            _LOG.warning("annotations left out: %s", exc)
            return cls(mapper, run_dir=run_dir, error=str(exc))
        return cls(mapper, found, run_dir=run_dir)

    @property
    def annotations(self) -> list[Annotation]:
        """All annotations, oldest first (empty when the file could not be used)."""
        with self._lock:
            return [] if self.error else list(self._set.annotations)

    def __len__(self) -> int:
        return len(self.annotations)

    def for_object(self, object_id: int) -> list[Annotation]:
        """The annotations of one instance, oldest first."""
        return [a for a in self.annotations if a.object_id == int(object_id)]

    def add(
        self,
        object_id: int,
        text: str,
        pose: Any,
        *,
        source: dict[str, Any] | None = None,
        time: str | None = None,
    ) -> Annotation:
        """Embed a text about an instance, keep it, and write the run folder's file (atomically) when there is one.

        Args:
            object_id: The instance.
            text: What was learned.
            pose: 4x4 camera-to-world pose of the view the text describes.
            source: JSON-able provenance (model, question, view).
            time: UTC ISO 8601 time (default: now).

        Returns:
            The new annotation.

        Raises:
            AnnotationsError: The run's annotations file cannot be used (:attr:`error`) or is rewritten by another
                embedder meanwhile; or a malformed field.
            OSError: The write failed (the file on disk is unchanged; the annotation is not kept).
        """
        if self.error:
            raise AnnotationsError(f"cannot add annotations: {self.error}")
        embedding = np.asarray(self.mapper.text.encode(text), np.float32)
        annotation = make_annotation(object_id, text, embedding, pose, time=time, source=source)
        embedder, dim = _embedder_of(self.mapper)
        with self._lock:
            if self.run_dir is not None:
                self._set = append_annotations(self.run_dir, [annotation], embedder=embedder, feature_dim=dim)
            else:
                self._set = AnnotationSet([*self._set.annotations, annotation], embedder, dim)
            self._arrays = None
        return annotation

    def query(self, text: str, top_k: int = 5) -> list[FusedHit]:
        """A text query over the instances and their annotations, best first.

        The fusion rule is :mod:`o2vmap.semantic.annotations`'s: exactly the map's cosine ranking when no annotation
        matches.

        Raises:
            TypeError, ValueError: From :meth:`Mapper.query` (a non-text or empty query, ``top_k`` < 1).
        """
        hits = self.mapper.query(text, top_k=top_k)
        with self._lock:
            if self.error or not self._set.annotations:
                return instance_hits(hits, top_k)
            if self._arrays is None:
                self._arrays = self._set.arrays()
            ids, features = self._arrays
            texts = [a.text for a in self._set.annotations]
        encoder = self.mapper.text
        return fuse_annotations(
            hits,
            self.mapper.voxel_map.instances(),
            ids,
            features,
            encoder.encode(text),
            encoder.negative_features,
            top_k,
            texts,
        )


def _embedder_of(mapper: Any) -> tuple[str, int]:
    """``(name, feature dimension)`` of a mapper's embedder."""
    return str(mapper.embedder.name), int(mapper.embedder.dim)
