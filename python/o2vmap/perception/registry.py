"""Backends by config name: ``make_segmenter(name, **fields)``, ``make_embedder(name, **fields)``.

The same from typed settings: ``build_segmenter(name, settings)``, ``build_embedder(name, settings)``; the text
side of an embedder alone (a saved map answering text queries): ``build_text_embedder(name, settings)``.

Segmenters: ``mobilesam``, ``sam``, ``felzenszwalb``, ``gt``. Embedders: ``clip``, ``conse``, ``oracle`` and
``auto`` (the default: ``clip`` when open_clip weights are found locally, else ``conse``; the choice is logged
and kept in the embedder's ``auto_choice`` attribute). Model weights are loaded once per process and reused.
The lists :data:`SEGMENTERS` and :data:`EMBEDDERS` are the names the mapper's config accepts; this module
imports no model code until a backend is built.
"""

from __future__ import annotations

import logging
from dataclasses import fields
from typing import TYPE_CHECKING, Any

from o2vmap.perception.config import (
    EMBEDDER_NAMES,
    SEGMENTER_CONFIGS,
    SEGMENTER_NAMES,
    ClipConfig,
    ConseConfig,
    EmbedderSettings,
    OracleConfig,
    SegmenterSettings,
)

if TYPE_CHECKING:
    from o2vmap.perception.embedder import Embedder
    from o2vmap.perception.segmenter import Segmenter

logger = logging.getLogger(__name__)

SEGMENTERS: tuple[str, ...] = SEGMENTER_NAMES
"""Segmenter names: ``mobilesam``, ``sam``, ``felzenszwalb``, ``gt``."""
EMBEDDERS: tuple[str, ...] = EMBEDDER_NAMES
"""Embedder names: ``auto``, ``clip``, ``conse``, ``oracle``."""


def make_segmenter(name: str = "mobilesam", **config: Any) -> Segmenter:
    """Build a segmenter by name.

    Args:
        name: One of :data:`SEGMENTERS`.
        **config: Fields of the backend's config dataclass (see :mod:`o2vmap.perception.config`).

    Returns:
        The segmenter.

    Raises:
        ValueError: On an unknown name or a bad value (the message names the field).
        TypeError: On an unknown config field.
    """
    if name not in SEGMENTERS:
        raise ValueError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")
    kind = SEGMENTER_CONFIGS[name]
    if kind is None:
        if config:
            raise TypeError(f"the {name} segmenter takes no config, got {sorted(config)}")
        return _segmenter(name, None)
    return _segmenter(name, kind(**config))


def build_segmenter(name: str, settings: SegmenterSettings | None = None) -> Segmenter:
    """Build the segmenter ``name`` from its typed settings.

    Args:
        name: One of :data:`SEGMENTERS`.
        settings: The settings of every segmenter (defaults when None); ``settings.<name>`` is used.

    Returns:
        The segmenter.

    Raises:
        ValueError: On an unknown name.
    """
    settings = settings if settings is not None else SegmenterSettings()
    return _segmenter(name, settings.of(name))


def make_embedder(name: str = "auto", **config: Any) -> Embedder:
    """Build an embedder by name.

    Args:
        name: One of :data:`EMBEDDERS`.
        **config: Fields of the backend's config dataclass. For ``auto``, the fields of
            :class:`~o2vmap.perception.config.ClipConfig` and :class:`~o2vmap.perception.config.ConseConfig`
            are both accepted; each backend takes those it knows.

    Returns:
        The embedder.

    Raises:
        ValueError: On an unknown name or a bad value (the message names the field).
        TypeError: On an unknown config field.
    """
    if name == "conse":
        return _embedder("conse", ConseConfig(**config))
    if name == "clip":
        return _embedder("clip", ClipConfig(**config))
    if name == "oracle":
        return _embedder("oracle", OracleConfig(**config))
    if name == "auto":
        clip_keys = {f.name for f in fields(ClipConfig)}
        conse_keys = {f.name for f in fields(ConseConfig)}
        unknown = set(config) - clip_keys - conse_keys
        if unknown:
            raise TypeError(f"unknown embedder config fields {sorted(unknown)}")
        clip = ClipConfig(**{k: v for k, v in config.items() if k in clip_keys})
        conse = ConseConfig(**{k: v for k, v in config.items() if k in conse_keys})
        return _make_auto(clip, conse)
    raise ValueError(f"unknown embedder {name!r}; choose one of {', '.join(EMBEDDERS)}")


def build_embedder(name: str, settings: EmbedderSettings | None = None) -> Embedder:
    """Build the embedder ``name`` from its typed settings.

    Args:
        name: One of :data:`EMBEDDERS`.
        settings: The settings of every embedder (defaults when None); ``settings.<name>`` is used
            (``auto``: ``settings.clip`` and ``settings.conse``).

    Returns:
        The embedder.

    Raises:
        ValueError: On an unknown name.
    """
    settings = settings if settings is not None else EmbedderSettings()
    chosen = settings.of(name)
    if name == "auto":
        return _make_auto(chosen["clip"], chosen["conse"])
    return _embedder(name, chosen)


def build_text_embedder(name: str, settings: EmbedderSettings | None = None, used: str | None = None) -> Embedder:
    """The text side of the embedder ``name``, for a saved map that only answers text queries.

    ``conse`` and ``oracle`` give a :class:`~o2vmap.perception.text_only.TextOnlyEmbedder`: the sentence model
    alone (no image classifier, no class-name table), on the CPU, built on the first phrase missing from the
    encoded-query cache; ``clip`` the whole CLIP embedder (open_clip builds the text and image towers together).

    Args:
        name: One of :data:`EMBEDDERS`.
        settings: The settings of every embedder (defaults when None).
        used: The embedder the map was made with, when known (a run's summary): what ``auto`` stands for.

    Returns:
        The embedder (its ``name`` and ``dim`` are the full embedder's).

    Raises:
        ValueError: On an unknown name.
    """
    settings = settings if settings is not None else EmbedderSettings()
    if name not in EMBEDDERS:
        raise ValueError(f"unknown embedder {name!r}; choose one of {', '.join(EMBEDDERS)}")
    if name == "auto":
        if used not in ("conse", "clip"):
            return build_embedder(name, settings)  # which one auto stands for is decided as when mapping
        name = used
    if name == "clip":
        return build_embedder(name, settings)
    from o2vmap.perception.sentence import DIM, choose_backend, get_sentence_encoder, packaged_model_dir
    from o2vmap.perception.text_only import QueryCache, TextOnlyEmbedder, sentence_identity

    config = settings.conse if name == "conse" else settings.oracle
    folder = config.sentence_model if config.sentence_model is not None else str(packaged_model_dir())
    template = "{}" if name == "conse" else settings.oracle.class_template  # the oracle's queries are templated
    backend = choose_backend(folder, "cpu")

    def build() -> Any:
        encoder = get_sentence_encoder(folder, "cpu", backend)
        return lambda texts: encoder.encode([template.format(t) for t in texts])

    cache = QueryCache(sentence_identity(name, folder, backend, template))
    return TextOnlyEmbedder(name, DIM, build, simulated=name == "oracle", cache=cache)


def _segmenter(name: str, config: Any) -> Segmenter:
    if name == "felzenszwalb":
        from o2vmap.perception.felzenszwalb import FelzenszwalbSegmenter

        return FelzenszwalbSegmenter(config)
    if name == "gt":
        from o2vmap.perception.gt import GroundTruthSegmenter

        return GroundTruthSegmenter()
    if name == "mobilesam":
        from o2vmap.perception.mobilesam import MobileSamSegmenter

        return MobileSamSegmenter(config)
    if name == "sam":
        from o2vmap.perception.sam import SamSegmenter

        return SamSegmenter(config)
    raise ValueError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")


def _embedder(name: str, config: Any) -> Embedder:
    if name == "conse":
        from o2vmap.perception.conse import ConseEmbedder

        return ConseEmbedder(config)
    if name == "clip":
        from o2vmap.perception.clip import ClipEmbedder

        return ClipEmbedder(config)
    if name == "oracle":
        from o2vmap.perception.oracle import OracleEmbedder

        return OracleEmbedder(config)
    raise ValueError(f"unknown embedder {name!r}; choose one of {', '.join(EMBEDDERS)}")


def _make_auto(clip_config: ClipConfig, conse_config: ConseConfig) -> Embedder:
    from o2vmap.perception.clip import find_local_clip_weights

    found = find_local_clip_weights(clip_config)
    embedder: Embedder
    if found is not None:
        reason = f"open_clip weights found locally ({found})"
        embedder = _embedder("clip", clip_config)
    elif clip_config.download:
        reason = f"no local open_clip weights for {clip_config.model_name}; downloading them (download=true)"
        embedder = _embedder("clip", clip_config)
    else:
        reason = (
            f"no local open_clip weights for {clip_config.model_name} "
            f"(pretrained={clip_config.pretrained!r}); using ConSE (EfficientNet-Lite0 + MiniLM), not CLIP "
            "(--set perception.embedders.clip.download=true fetches CLIP)"
        )
        embedder = _embedder("conse", conse_config)
    embedder.auto_choice = f"{embedder.name}: {reason}"  # type: ignore[attr-defined]
    logger.warning("embedder auto chose %s", embedder.auto_choice)  # type: ignore[attr-defined]
    return embedder
