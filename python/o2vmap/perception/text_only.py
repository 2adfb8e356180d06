"""The text side of an embedder, for a loaded run that only answers text queries, and its encoded-query cache.

A text query of a saved map needs the embedder's text encoder, not its image model: :class:`TextOnlyEmbedder`
has the embedder's ``name``, ``dim`` and ``encode_text`` and refuses ``encode_masks``. Its encoder is built on the
first text it has not encoded before, so a query whose phrases (and the canonical negatives) are all in the
:class:`QueryCache` loads no model at all. :func:`o2vmap.perception.registry.build_text_embedder` makes one from
the settings.

The cache is a folder per encoder identity (the backend name, the weights file's path, size and modification
time, the sentence template, the numeric backend) in ``$O2VMAP_CACHE/queries`` (see
:func:`o2vmap.perception.cache.cache_dir`), with a small file per phrase: its text and its float32 feature as
computed by that encoder, so a hit gives exactly the feature a fresh encoding would. Files are written atomically,
in a background thread (the process waits for them at exit);
a cache that cannot be read or written is not an error (logged). Nothing is evicted: a phrase takes 1.7 KB.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import os
import queue
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.perception.cache import cache_dir
from o2vmap.perception.embedder import Embedder, check_texts
from o2vmap.perception.masks import MaskSet

logger = logging.getLogger(__name__)


class QueryCache:
    """Encoded phrases of one text encoder: one small ``.npz`` file a phrase in the encoder's folder (thread-safe).

    A phrase is looked up by the digest of its text (the file holds the text too, checked on reading), so a lookup
    or an addition costs one small file whatever the number of phrases kept.

    Attributes:
        path: The encoder's cache folder.
    """

    def __init__(self, identity: str, folder: str | os.PathLike[str] | None = None) -> None:
        """The cache of an encoder.

        Args:
            identity: What makes two encoders give the same features (see the module docstring).
            folder: The cache folder (default ``cache_dir("queries")``); the encoder's phrases go to a folder in it.
        """
        digest = hashlib.blake2b(identity.encode("utf-8"), digest_size=12).hexdigest()
        root = Path(folder) if folder is not None else cache_dir("queries")
        self.path = root / f"text_{digest}"
        self._lock = threading.Lock()
        self._memory: dict[str, np.ndarray] = {}
        self._unwritable: set[str] = set()
        self._pending: queue.Queue[tuple[str, np.ndarray] | None] = queue.Queue()
        self._writer: threading.Thread | None = None

    def _file(self, text: str) -> Path:
        return self.path / (hashlib.blake2b(text.encode("utf-8"), digest_size=16).hexdigest() + ".npz")

    def __len__(self) -> int:
        """Phrases kept (on disk, and in memory when the disk could not be written)."""
        self.flush()
        with self._lock:
            on_disk = {p.stem for p in self.path.glob("*.npz")} if self.path.is_dir() else set()
            return len(on_disk | {self._file(t).stem for t in self._unwritable})

    def get(self, texts: Sequence[str]) -> dict[str, np.ndarray]:
        """The cached features of those ``texts`` that are cached (a broken file counts as not cached)."""
        found: dict[str, np.ndarray] = {}
        with self._lock:
            for text in dict.fromkeys(texts):
                if text in self._memory:
                    found[text] = self._memory[text]
                    continue
                path = self._file(text)
                try:
                    with np.load(path, allow_pickle=False) as saved:
                        if str(saved["text"]) == text and saved["feature"].ndim == 1:
                            found[text] = saved["feature"].astype(np.float32)
                except FileNotFoundError:
                    continue
                except (OSError, ValueError, KeyError) as exc:  # rewritten on the next encoding
                    logger.info("query cache %s not read: %s", path, exc)
        return found

    def put(self, features: dict[str, np.ndarray]) -> None:
        """Keep phrases: at once in memory, and on disk by a background thread.

        A file a phrase, written atomically, so a query does not wait for the disk (:meth:`flush` waits, and so
        does the process at exit). A failed write is logged; the phrase stays in memory.
        """
        with self._lock:
            for text, feature in features.items():
                vector = np.array(feature, np.float32)
                self._memory[text] = vector
                self._pending.put((text, vector))
            if self._writer is None:
                self._writer = threading.Thread(target=self._write_pending, name="o2vmap-query-cache", daemon=True)
                self._writer.start()
                atexit.register(self.flush)

    def flush(self) -> None:
        """Wait until every phrase kept so far is on disk (or known unwritable)."""
        if self._writer is not None:
            self._pending.join()

    def _write_pending(self) -> None:
        while True:
            item = self._pending.get()
            try:
                if item is not None:
                    self._write(*item)
            except Exception as exc:  # the writer must live on: flush() waits for every item
                logger.info("query cache %s: phrase not written: %s", self.path, exc)
                with self._lock:
                    self._unwritable.add(item[0])
            finally:
                self._pending.task_done()

    def _write(self, text: str, vector: np.ndarray) -> None:
        path = self._file(text)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")
            np.savez(tmp, text=np.array(text), feature=vector)
            os.replace(tmp, path)
        except OSError as exc:
            logger.info("query cache %s not written: %s", path, exc)
            with self._lock:
                self._unwritable.add(text)


class TextOnlyEmbedder(Embedder):
    """An embedder's text encoder alone (``encode_masks`` refuses), built on first need, with a query cache.

    Attributes:
        name: The embedder's name (``conse``, ``oracle``, ``clip``).
        dim: Its feature dimension.
        simulated: As the embedder's (True for ``oracle``).
        cache: The :class:`QueryCache` (None: none).
    """

    def __init__(
        self,
        name: str,
        dim: int,
        build: Callable[[], Callable[[list[str]], np.ndarray]],
        *,
        simulated: bool = False,
        cache: QueryCache | None = None,
    ) -> None:
        """Wrap a text encoder that is built when a text is not cached.

        Args:
            name: The embedder's name.
            dim: The feature dimension.
            build: Builds the encoder: a function of a list of texts returning float32 ``(T, dim)`` unit rows.
            simulated: Whether the embedder's features are simulated from ground truth.
            cache: Encoded phrases (None: no cache).
        """
        self.name = name
        self.dim = int(dim)
        self.simulated = simulated
        self.cache = cache
        self._build = build
        self._encode: Callable[[list[str]], np.ndarray] | None = None
        self._lock = threading.Lock()

    @property
    def loaded(self) -> bool:
        """Whether the text model has been built (it is not while every text came from the cache)."""
        return self._encode is not None

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        """Refuse: this embedder only encodes text (the run was loaded to answer queries)."""
        raise RuntimeError(
            f"the {self.name} embedder of this run was loaded for text queries only; it encodes no masks"
        )

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """See :meth:`Embedder.encode_text`; cached phrases are not encoded again."""
        texts = check_texts(texts)
        found = self.cache.get(texts) if self.cache is not None else {}
        missing = [t for t in dict.fromkeys(texts) if t not in found]
        if missing:
            with self._lock:
                if self._encode is None:
                    self._encode = self._build()
                encoded = np.asarray(self._encode(missing), np.float32)
            fresh = {t: f for t, f in zip(missing, encoded, strict=True)}
            if self.cache is not None:
                self.cache.put(fresh)
            found = {**found, **fresh}
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([found[t] for t in texts]).astype(np.float32)


def sentence_identity(name: str, model_dir: str | Path, backend: str, template: str = "{}") -> str:
    """The cache identity of a sentence-model text encoder (see the module docstring)."""
    weights = Path(model_dir) / "model.safetensors"
    stat: Any = weights.stat() if weights.is_file() else None
    where = f"{weights.resolve()}:{stat.st_size}:{stat.st_mtime_ns}" if stat is not None else str(weights)
    return f"{name}|{where}|{backend}|{template}"
