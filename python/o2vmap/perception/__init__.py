"""Perception: segment-everything masks, language embedders and relevancy.

Interfaces used by the rest of o2vmap (kept stable):

- :class:`MaskSet` (``masks`` bool ``(M, H, W)``, ``scores`` float32 ``(M,)``, ``boxes`` int32 ``(M, 4)``
  xyxy with exclusive max) and :func:`to_label_maps` -> int32 ``(3, H, W)``, -1 = none.
- :class:`Segmenter` ``.segment(rgb) -> MaskSet``; :func:`make_segmenter` (``mobilesam``, ``sam``,
  ``felzenszwalb``, ``gt``).
- :class:`Embedder` ``.encode_masks(rgb, mask_set) -> (features (M, D) unit-norm, confidence (M,))``,
  ``.encode_text(texts) -> (T, D)``, ``.dim``, ``.name``; :func:`make_embedder` (``auto``, ``clip``,
  ``conse``, ``oracle``).
- :func:`relevancy` (LERF: min over negatives of softmax(10 [cos_pos, cos_neg])[0]).

Heavy modules (torch models) are imported only when their backend is built.
"""

from o2vmap.perception.embedder import Embedder
from o2vmap.perception.masks import MaskSet, masks_to_boxes, to_label_maps
from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS, make_embedder, make_segmenter
from o2vmap.perception.relevancy import DEFAULT_NEGATIVES, relevancy
from o2vmap.perception.segmenter import Segmenter

__all__ = [
    "DEFAULT_NEGATIVES",
    "EMBEDDERS",
    "SEGMENTERS",
    "Embedder",
    "MaskSet",
    "Segmenter",
    "make_embedder",
    "make_segmenter",
    "masks_to_boxes",
    "relevancy",
    "to_label_maps",
]
