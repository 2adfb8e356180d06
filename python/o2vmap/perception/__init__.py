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

``import o2vmap.perception`` and its settings (:mod:`o2vmap.perception.config`) load no torch: :class:`Embedder`
is imported on first use (module ``__getattr__``), and heavy modules only when their backend is built.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from o2vmap.perception.embedder import Embedder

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
    """Import :class:`Embedder` (torch) on first use."""
    if name == "Embedder":
        from o2vmap.perception.embedder import Embedder

        globals()["Embedder"] = Embedder
        return Embedder
    raise AttributeError(f"module 'o2vmap.perception' has no attribute {name!r}")
