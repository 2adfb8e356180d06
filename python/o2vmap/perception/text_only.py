"""The text side of an embedder, for a loaded run that only answers text queries, and its encoded-query cache.

A text query of a saved map needs the embedder's text encoder, not its image model: :class:`TextOnlyEmbedder`
has the embedder's ``name``, ``dim`` and ``encode_text`` and refuses ``encode_masks``. Its encoder is built on the
first text it has not encoded before, so a query whose phrases (and the canonical negatives) are all in the
:class:`QueryCache` loads no model at all. :func:`o2vmap.perception.registry.build_text_embedder` makes one from
the settings.

The cache is a file per encoder identity (the backend name, the weights file's path, size and modification time,
the sentence template, the numeric backend) in ``$O2VMAP_CACHE/queries`` (see
:func:`o2vmap.perception.cache.cache_dir`): ``texts`` and their float32 ``features`` as computed by that encoder,
so a hit gives exactly the features a fresh encoding would. It keeps the :data:`QueryCache.LIMIT` newest phrases;
it is rewritten atomically on each new phrase; a cache folder that cannot be read or written is not an error
(logged).
"""

from __future__ import annotations

import hashlib
import logging
import os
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
    """Encoded phrases of one text encoder, kept in one ``.npz`` file (thread-safe).

    Attributes:
        path: The cache file.
    """

    LIMIT = 20000
    """Phrases kept (the oldest are dropped past it)."""

    def __init__(self, identity: str, folder: str | os.PathLike[str] | None = None) -> None:
        """Open (read) the cache of an encoder.

        Args:
            identity: What makes two encoders give the same features (see the module docstring).
            folder: The cache folder (default ``cache_dir("queries")``).
        """
        digest = hashlib.blake2b(identity.encode("utf-8"), digest_size=12).hexdigest()
        self.path = Path(folder) if folder is not None else cache_dir("queries")
        self.path = self.path / f"text_{digest}.npz"
        self._lock = threading.Lock()
        self._features: dict[str, np.ndarray] = {}
        try:
            if self.path.is_file():
                with np.load(self.path, allow_pickle=False) as saved:
                    texts, features = saved["texts"], saved["features"]
                if texts.ndim == 1 and features.ndim == 2 and len(texts) == len(features):
                    self._features = {
                        str(t): f for t, f in zip(texts.tolist(), features.astype(np.float32), strict=True)
                    }
        except (OSError, ValueError, KeyError) as exc:  # a broken cache file is rewritten on the next phrase
            logger.info("query cache %s not read: %s", self.path, exc)

    def __len__(self) -> int:
        with self._lock:
            return len(self._features)

    def get(self, texts: Sequence[str]) -> dict[str, np.ndarray]:
        """The cached features of those ``texts`` that are cached."""
        with self._lock:
            return {t: self._features[t] for t in texts if t in self._features}

    def put(self, features: dict[str, np.ndarray]) -> None:
        """Add phrases and write the file (atomically; a failed write is logged, the phrases stay in memory)."""
        if not features:
            return
        with self._lock:
            for text, feature in features.items():
                self._features.pop(text, None)
                self._features[text] = np.asarray(feature, np.float32)
            while len(self._features) > self.LIMIT:
                self._features.pop(next(iter(self._features)))
            texts = np.array(list(self._features), dtype=str)
            stacked = np.stack(list(self._features.values())).astype(np.float32)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")
                np.savez(tmp, texts=texts, features=stacked)
                os.replace(tmp, self.path)
            except OSError as exc:
                logger.info("query cache %s not written: %s", self.path, exc)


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
