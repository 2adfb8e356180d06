"""Perception: segment-everything masks, language embedders and relevancy.

Interfaces used by the rest of o2vmap (kept stable):

- :class:`MaskSet` (``masks`` bool ``(M, H, W)``, ``scores`` float32 ``(M,)``, ``boxes`` int32 ``(M, 4)``
  xyxy with exclusive max) and :func:`to_label_maps` -> int32 ``(3, H, W)``, -1 = none.
- :class:`Segmenter` ``.segment(rgb) -> MaskSet``; :func:`make_segmenter` (``mobilesam``, ``sam``,
  ``felzenszwalb``, ``gt``), :func:`build_segmenter` from typed settings.
- :class:`Embedder` ``.encode_masks(rgb, mask_set) -> (features (M, D) unit-norm, confidence (M,))``,
  ``.encode_text(texts) -> (T, D)``, ``.dim``, ``.name``; :func:`make_embedder` (``auto``, ``clip``,
  ``conse``, ``oracle``), :func:`build_embedder` from typed settings.
- :func:`relevancy` (LERF: min over negatives of softmax(10 [cos_pos, cos_neg])[0]).

Names are imported on first use (module ``__getattr__``): ``import o2vmap.perception`` and its settings
(:mod:`o2vmap.perception.config`) load no torch; heavy modules are imported only when their backend is built.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from o2vmap.perception.embedder import Embedder
    from o2vmap.perception.masks import MaskSet, masks_to_boxes, to_label_maps
    from o2vmap.perception.registry import (
        EMBEDDERS,
        SEGMENTERS,
        build_embedder,
        build_segmenter,
        make_embedder,
        make_segmenter,
    )
    from o2vmap.perception.relevancy import DEFAULT_NEGATIVES, relevancy
    from o2vmap.perception.segmenter import Segmenter

_WHERE: dict[str, str] = {
    "DEFAULT_NEGATIVES": "o2vmap.perception.relevancy",
    "EMBEDDERS": "o2vmap.perception.registry",
    "SEGMENTERS": "o2vmap.perception.registry",
    "Embedder": "o2vmap.perception.embedder",
    "MaskSet": "o2vmap.perception.masks",
    "Segmenter": "o2vmap.perception.segmenter",
    "build_embedder": "o2vmap.perception.registry",
    "build_segmenter": "o2vmap.perception.registry",
    "make_embedder": "o2vmap.perception.registry",
    "make_segmenter": "o2vmap.perception.registry",
    "masks_to_boxes": "o2vmap.perception.masks",
    "relevancy": "o2vmap.perception.relevancy",
    "to_label_maps": "o2vmap.perception.masks",
}

__all__ = [
    "DEFAULT_NEGATIVES",
    "EMBEDDERS",
    "SEGMENTERS",
    "Embedder",
    "MaskSet",
    "Segmenter",
    "build_embedder",
    "build_segmenter",
    "make_embedder",
    "make_segmenter",
    "masks_to_boxes",
    "relevancy",
    "to_label_maps",
]


def __getattr__(name: str) -> Any:
    """Import a public name on first use."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'o2vmap.perception' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names."""
    return sorted(set(globals()) | set(_WHERE))
