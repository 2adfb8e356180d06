"""Backends by config name: ``make_segmenter(name, **config)`` and ``make_embedder(name, **config)``.

Segmenters: ``mobilesam``, ``sam``, ``felzenszwalb``, ``gt``. Embedders: ``clip``, ``conse``, ``oracle`` and
``auto`` (the default: ``clip`` when open_clip weights are found locally, else ``conse``; the choice is logged
and kept in the embedder's ``auto_choice`` attribute). Model weights are loaded once per process and reused.
"""

from __future__ import annotations

import logging
from typing import Any

from o2vmap.perception.embedder import Embedder
from o2vmap.perception.segmenter import Segmenter

logger = logging.getLogger(__name__)

SEGMENTERS: tuple[str, ...] = ("mobilesam", "sam", "felzenszwalb", "gt")
EMBEDDERS: tuple[str, ...] = ("auto", "clip", "conse", "oracle")


def make_segmenter(name: str = "mobilesam", **config: Any) -> Segmenter:
    """Build a segmenter by name.

    Args:
        name: One of :data:`SEGMENTERS`.
        **config: Fields of the backend's config dataclass (see :mod:`o2vmap.perception.config`).

    Returns:
        The segmenter.

    Raises:
        ValueError: On an unknown name.
        TypeError: On an unknown config field.
    """
    if name == "felzenszwalb":
        from o2vmap.perception.config import FelzenszwalbConfig
        from o2vmap.perception.felzenszwalb import FelzenszwalbSegmenter

        return FelzenszwalbSegmenter(FelzenszwalbConfig(**config))
    if name == "gt":
        from o2vmap.perception.gt import GroundTruthSegmenter

        if config:
            raise TypeError(f"the gt segmenter takes no config, got {sorted(config)}")
        return GroundTruthSegmenter()
    if name == "mobilesam":
        from o2vmap.perception.config import MobileSamConfig
        from o2vmap.perception.mobilesam import MobileSamSegmenter

        return MobileSamSegmenter(MobileSamConfig(**config))
    if name == "sam":
        from o2vmap.perception.config import SamConfig
        from o2vmap.perception.sam import SamSegmenter

        return SamSegmenter(SamConfig(**config))
    raise ValueError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")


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
        ValueError: On an unknown name.
    """
    if name == "conse":
        from o2vmap.perception.config import ConseConfig
        from o2vmap.perception.conse import ConseEmbedder

        return ConseEmbedder(ConseConfig(**config))
    if name == "clip":
        from o2vmap.perception.clip import ClipEmbedder
        from o2vmap.perception.config import ClipConfig

        return ClipEmbedder(ClipConfig(**config))
    if name == "oracle":
        from o2vmap.perception.config import OracleConfig
        from o2vmap.perception.oracle import OracleEmbedder

        return OracleEmbedder(OracleConfig(**config))
    if name == "auto":
        return _make_auto(config)
    raise ValueError(f"unknown embedder {name!r}; choose one of {', '.join(EMBEDDERS)}")


def _make_auto(config: dict[str, Any]) -> Embedder:
    from dataclasses import fields

    from o2vmap.perception.clip import find_local_clip_weights
    from o2vmap.perception.config import ClipConfig, ConseConfig

    clip_keys = {f.name for f in fields(ClipConfig)}
    conse_keys = {f.name for f in fields(ConseConfig)}
    unknown = set(config) - clip_keys - conse_keys
    if unknown:
        raise TypeError(f"unknown embedder config fields {sorted(unknown)}")
    clip_config = ClipConfig(**{k: v for k, v in config.items() if k in clip_keys})
    found = find_local_clip_weights(clip_config)
    embedder: Embedder
    if found is not None:
        from o2vmap.perception.clip import ClipEmbedder

        reason = f"open_clip weights found locally ({found})"
        embedder = ClipEmbedder(clip_config)
    else:
        from o2vmap.perception.conse import ConseEmbedder

        reason = (
            f"no local open_clip weights for {clip_config.model_name} "
            f"(pretrained={clip_config.pretrained!r}); using ConSE (EfficientNet-Lite0 + MiniLM), not CLIP"
        )
        embedder = ConseEmbedder(ConseConfig(**{k: v for k, v in config.items() if k in conse_keys}))
    embedder.auto_choice = f"{embedder.name}: {reason}"  # type: ignore[attr-defined]
    logger.warning("embedder auto chose %s", embedder.auto_choice)  # type: ignore[attr-defined]
    return embedder
