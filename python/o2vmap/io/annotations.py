"""Instance annotations of a run folder: what the agent learned by looking at an object (``annotations.json``).

An annotation is a text about one instance of the retrieval map (a vision-language model's caption of a view
rendered from the map, e.g. "a world map on a wall display"), its embedding by the map's text encoder (the space of
the instance features, so queries can be matched against it), the camera pose of the view, and when it was made.

The file sits beside the run folder's manifest and is independent of it: the run's saves (``o2vmap map``,
``--resume`` included) never write or delete it, and instance ids are stable and append-only, so an annotation stays
attached to its instance across saves. Layout::

    {"format": "o2vmap-annotations", "version": 1, "embedder": "oracle", "feature_dim": 384,
     "annotations": [{"uid", "object_id", "text", "embedding": [D floats], "pose": [[4 floats] x 4],
                      "time": "2025-01-31T12:00:00.000000Z", "source": {...}}, ...]}

Every write is atomic (:func:`o2vmap.io.atomic.atomic_write_json`: readers see the old file or the whole new one).
:func:`append_annotations` re-reads the file before writing, so a second process adding annotations to the same run
(an MCP server and ``o2vmap plan``) keeps the other's, except for one added in the moment between that read and the
rename (there is no lock across processes).
This module is self-contained: it moves bytes and checks them; it knows nothing of mappers or embedders.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.io.atomic import atomic_write_json

ANNOTATIONS_FILE = "annotations.json"
"""File name of the annotations inside a run folder."""
ANNOTATIONS_FORMAT = "o2vmap-annotations"
"""The ``format`` field of the file."""
ANNOTATIONS_VERSION = 1
"""The format version this code writes and reads."""
MAX_TEXT = 2000
"""Longest annotation text kept, in characters."""


class AnnotationsError(ValueError):
    """An annotations file or record that is unreadable, of another format version, or malformed (names the file)."""


@dataclass(frozen=True)
class Annotation:
    """One learned fact about one instance."""

    object_id: int
    """Instance id in the retrieval map (stable, append-only)."""
    text: str
    """What was learned, e.g. a caption of the instance's rendered view."""
    embedding: np.ndarray
    """float32 ``(D,)`` unit-norm text-encoder feature of ``text`` (the instance features' space; a vector whose norm
    is off 1 by more than 1e-5 is normalised when read, a unit one is kept bit for bit)."""
    pose: np.ndarray
    """float64 ``(4, 4)`` camera-to-world pose (OpenCV camera) of the view the text describes."""
    time: str
    """UTC time it was made, ISO 8601 with a ``Z`` suffix."""
    uid: str = field(default_factory=lambda: uuid.uuid4().hex)
    """Unique id of the record (merging key of concurrent writers)."""
    source: dict[str, Any] = field(default_factory=dict)
    """Free-form JSON-able provenance: the model, the question asked, the view's size and mode, the located text."""

    def to_json(self) -> dict[str, Any]:
        """The record as stored in the file."""
        return {
            "uid": self.uid,
            "object_id": int(self.object_id),
            "text": self.text,
            "embedding": [float(x) for x in np.asarray(self.embedding, np.float32).reshape(-1)],
            "pose": [[float(x) for x in row] for row in np.asarray(self.pose, np.float64).reshape(4, 4)],
            "time": self.time,
            "source": self.source,
        }


@dataclass
class AnnotationSet:
    """The annotations of one run, in the order they were made, with the text space they were embedded in."""

    annotations: list[Annotation] = field(default_factory=list)
    """The records."""
    embedder: str | None = None
    """Name of the embedder whose text encoder made the embeddings (None: unknown, e.g. an empty set)."""
    feature_dim: int | None = None
    """Embedding dimension D (None: unknown)."""

    def for_object(self, object_id: int) -> list[Annotation]:
        """The annotations of one instance, oldest first."""
        return [a for a in self.annotations if a.object_id == int(object_id)]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(object_ids (A,) int64, embeddings (A, D) float32)`` of all annotations (``D`` = 0 when empty)."""
        if not self.annotations:
            return np.zeros(0, np.int64), np.zeros((0, self.feature_dim or 0), np.float32)
        ids = np.array([a.object_id for a in self.annotations], np.int64)
        return ids, np.stack([np.asarray(a.embedding, np.float32) for a in self.annotations])

    def __len__(self) -> int:
        return len(self.annotations)


def annotations_path(run_dir: str | os.PathLike[str]) -> Path:
    """``RUN_DIR/annotations.json``."""
    return Path(run_dir) / ANNOTATIONS_FILE


def utc_now() -> str:
    """The current UTC time, ISO 8601 with microseconds and a ``Z`` suffix."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def make_annotation(
    object_id: int,
    text: str,
    embedding: Sequence[float] | np.ndarray,
    pose: Sequence[Sequence[float]] | np.ndarray,
    *,
    time: str | None = None,
    source: dict[str, Any] | None = None,
) -> Annotation:
    """A checked :class:`Annotation` (the embedding is normalised; the time defaults to now).

    Raises:
        AnnotationsError: A negative ``object_id``, an empty ``text``, an embedding that is not a finite non-zero
            vector, or a pose that is not 16 finite numbers (the message names the field).
    """
    return _annotation(
        {"object_id": object_id, "text": text, "embedding": embedding, "pose": pose, "time": time or utc_now()}
        | {"uid": uuid.uuid4().hex, "source": dict(source or {})},
        "annotation",
    )


def read_annotations(run_dir: str | os.PathLike[str]) -> AnnotationSet:
    """The annotations of a run folder (an empty set when it has none yet).

    Args:
        run_dir: The run folder.

    Returns:
        The annotations in file order.

    Raises:
        AnnotationsError: The file is not valid JSON, of another format or version, or holds a malformed record
            (the message names the file and the record).
    """
    path = annotations_path(run_dir)
    if not path.is_file():
        return AnnotationSet()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AnnotationsError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != ANNOTATIONS_FORMAT:
        raise AnnotationsError(f"{path}: not an o2vmap annotations file (format != {ANNOTATIONS_FORMAT!r})")
    version = data.get("version")
    if version != ANNOTATIONS_VERSION:
        raise AnnotationsError(
            f"{path}: annotations format version {version!r}, this o2vmap reads version {ANNOTATIONS_VERSION}"
        )
    records = data.get("annotations")
    if not isinstance(records, list):
        raise AnnotationsError(f"{path}: 'annotations' is not a list")
    embedder = data.get("embedder")
    dim = data.get("feature_dim")
    if embedder is not None and not isinstance(embedder, str):
        raise AnnotationsError(f"{path}: 'embedder' is not a text")
    if dim is not None and (isinstance(dim, bool) or not isinstance(dim, int) or dim < 1):
        raise AnnotationsError(f"{path}: 'feature_dim' is not a positive integer: {dim!r}")
    annotations = [_annotation(r, f"{path}: annotations[{i}]") for i, r in enumerate(records)]
    for i, a in enumerate(annotations):
        if dim is not None and a.embedding.shape[0] != dim:
            raise AnnotationsError(
                f"{path}: annotations[{i}].embedding: {a.embedding.shape[0]} values, the file's feature_dim is {dim}"
            )
    return AnnotationSet(annotations, embedder, dim)


def write_annotations(run_dir: str | os.PathLike[str], annotations: AnnotationSet) -> Path:
    """Write exactly ``annotations`` as the run folder's file, atomically (readers see the old or the new file).

    Args:
        run_dir: The run folder (it must exist: annotations belong to a mapped run).
        annotations: The set; every embedding must have ``feature_dim`` values.

    Returns:
        The file written.

    Raises:
        FileNotFoundError: ``run_dir`` is not a folder.
        AnnotationsError: An embedding of another dimension than ``feature_dim``.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"run_dir: run folder not found: {root}")
    dim = annotations.feature_dim
    for i, a in enumerate(annotations.annotations):
        if dim is not None and a.embedding.shape[0] != dim:
            raise AnnotationsError(f"annotations[{i}].embedding: {a.embedding.shape[0]} values, expected {dim}")
    return atomic_write_json(
        annotations_path(root),
        {
            "format": ANNOTATIONS_FORMAT,
            "version": ANNOTATIONS_VERSION,
            "embedder": annotations.embedder,
            "feature_dim": dim,
            "annotations": [a.to_json() for a in annotations.annotations],
        },
    )


def append_annotations(
    run_dir: str | os.PathLike[str], new: Iterable[Annotation], *, embedder: str, feature_dim: int
) -> AnnotationSet:
    """Add annotations to a run folder's file: read what is on disk, add the new records, write atomically.

    Reading first keeps the records another process added since this one loaded the run (records already on disk,
    by ``uid``, are not added twice).

    Args:
        run_dir: The run folder.
        new: The records to add.
        embedder: Name of the embedder whose text encoder made their embeddings.
        feature_dim: Their dimension.

    Returns:
        The whole set written.

    Raises:
        FileNotFoundError: ``run_dir`` is not a folder.
        AnnotationsError: The file on disk is unreadable (it is then left as it is), or holds annotations of another
            embedder or dimension (they could not be compared with the new ones).
    """
    current = read_annotations(run_dir)
    if current.annotations and (current.embedder, current.feature_dim) != (embedder, feature_dim):
        raise AnnotationsError(
            f"{annotations_path(run_dir)}: holds annotations of embedder {current.embedder!r} "
            f"({current.feature_dim}-d), not {embedder!r} ({feature_dim}-d); move the file away to start anew"
        )
    known = {a.uid for a in current.annotations}
    merged = AnnotationSet(current.annotations + [a for a in new if a.uid not in known], embedder, feature_dim)
    write_annotations(run_dir, merged)
    return merged


def _annotation(record: object, where: str) -> Annotation:
    """An :class:`Annotation` from its JSON record, every field checked (errors start with ``where``)."""
    if not isinstance(record, dict):
        raise AnnotationsError(f"{where}: expected an object")
    object_id = record.get("object_id")
    if isinstance(object_id, bool) or not isinstance(object_id, int) or object_id < 0:
        raise AnnotationsError(f"{where}.object_id: expected an instance id >= 0, got {object_id!r}")
    text = record.get("text")
    if not isinstance(text, str) or not text.strip():
        raise AnnotationsError(f"{where}.text: expected a non-empty text")
    embedding = _finite_array(record.get("embedding"), f"{where}.embedding", None)
    norm = float(np.linalg.norm(embedding.astype(np.float64)))
    if not norm > 0:
        raise AnnotationsError(f"{where}.embedding: expected a non-zero vector")
    pose = _finite_array(record.get("pose"), f"{where}.pose", 16).astype(np.float64).reshape(4, 4)
    time = record.get("time")
    if not isinstance(time, str) or not time:
        raise AnnotationsError(f"{where}.time: expected an ISO 8601 text")
    uid = record.get("uid")
    if not isinstance(uid, str) or not uid:
        raise AnnotationsError(f"{where}.uid: expected a non-empty text")
    source = record.get("source", {})
    if not isinstance(source, dict):
        raise AnnotationsError(f"{where}.source: expected an object")
    return Annotation(
        object_id=object_id,
        text=text.strip()[:MAX_TEXT],
        embedding=embedding if abs(norm - 1.0) <= 1e-5 else (embedding / norm).astype(np.float32),
        pose=pose,
        time=time,
        uid=uid,
        source=source,
    )


def _finite_array(value: object, where: str, size: int | None) -> np.ndarray:
    """A flat float32 array of finite numbers (``size`` of them when given)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise AnnotationsError(f"{where}: expected numbers ({exc})") from exc
    if array.size == 0 or (size is None and array.ndim != 1):
        raise AnnotationsError(f"{where}: expected a flat list of numbers")
    flat = array.reshape(-1)
    if size is not None and flat.size != size:
        raise AnnotationsError(f"{where}: expected {size} numbers, got {flat.size}")
    if not np.all(np.isfinite(flat)):
        raise AnnotationsError(f"{where}: expected finite numbers")
    if size is None:
        if np.abs(flat).max() > np.finfo(np.float32).max:
            raise AnnotationsError(f"{where}: a value is too large for float32")
        return flat.astype(np.float32)
    return flat
