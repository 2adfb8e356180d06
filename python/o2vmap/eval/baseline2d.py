"""The ``2d`` baseline (OVSeg-like, per frame, no 3D map) and the pixel decision rule shared by every method.

The baseline sees only the current frame's masks and their embeddings. Its relevance image for a query is built
exactly like the per-pixel input of the 3D map: the frame's label maps (:func:`o2vmap.perception.to_label_maps`,
top-3 masks per pixel by score, the O2V scales) pick, per pixel and scale, one mask; the pixel's relevance to a
query is the maximum over scales of that mask's LERF relevancy (pixels no mask covers get 0). So the 2D and 3D
methods differ only in where the per-pixel relevance comes from (this frame's masks vs. the fused map).

Decision rule (:func:`decide`), applied to the relevance images of every method alike. The images come in one
stack: the ``Q`` queries first, then the scene's other classes (:func:`other_classes`: the ground-truth classes
that no query names, e.g. floor, wall, shelf), which compete for pixels but are never scored:

- ``classes`` (default): a pixel goes to the query with the highest relevance among the queries **and** the
  scene's other classes, when that relevance is above ``threshold`` (the paper's relevancy against the canonical
  negatives: 0.5 = no better than the closest of "object", "things", "stuff", "texture"); it is none of the
  queries when another class wins or when nothing beats the negatives (where the scene's classes are not known,
  that threshold alone says "none"). Each pixel goes to at most one query.
- ``argmax``: the same over the queries alone (the closed set of the scene's queries; the other classes'
  images are ignored), so a floor pixel goes to whichever query it resembles most once that beats the
  negatives.
- ``threshold``: each query on its own, pixels with relevance above ``threshold``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from o2vmap.perception import DEFAULT_NEGATIVES, MaskSet, to_label_maps
from o2vmap.perception.embedder import Embedder

RULES: tuple[str, ...] = ("classes", "argmax", "threshold")
"""Names of the decision rules of :func:`decide`."""

DEFAULT_RULE = "classes"
"""The default decision rule: argmax over the queries and the scene's other classes, thresholded."""

RULE_TEXT: dict[str, str] = {
    "classes": "argmax of relevance over the queries and the scene's other ground-truth classes; a pixel is none of "
    "the queries when another class wins or the best relevancy (against the canonical negatives) is <= threshold",
    "argmax": "argmax of relevance over the queries alone; none where the best relevancy (against the canonical "
    "negatives) is <= threshold",
    "threshold": "each query on its own: pixels whose relevancy (against the canonical negatives) is > threshold",
}
"""One line per rule, as reports record it."""

DEFAULT_THRESHOLD = 0.5
"""Relevance a pixel must exceed to be predicted (LERF relevancy: 0.5 = tie with the closest negative)."""


def pixel_relevance(label_maps: np.ndarray, mask_relevancy: np.ndarray) -> np.ndarray:
    """Per-pixel relevance from label maps and per-mask relevancy.

    Args:
        label_maps: int ``(S, H, W)`` mask id per pixel and scale, -1 = none.
        mask_relevancy: float ``(M, Q)`` relevancy of each mask to each query.

    Returns:
        float32 ``(Q, H, W)``: max over scales of the relevancy of the pixel's mask; 0 where no mask.

    Raises:
        ValueError: If a label refers to a mask that ``mask_relevancy`` does not have.
    """
    labels = np.asarray(label_maps)
    rel = np.asarray(mask_relevancy, dtype=np.float32)
    if labels.ndim != 3:
        raise ValueError(f"label_maps must be (S, H, W), got {labels.shape}")
    if rel.ndim != 2:
        raise ValueError(f"mask_relevancy must be (M, Q), got {rel.shape}")
    if labels.size and labels.max() >= rel.shape[0]:
        raise ValueError(f"label_maps refer to mask {labels.max()} but mask_relevancy has {rel.shape[0]} rows")
    padded = np.concatenate([np.zeros((1, rel.shape[1]), dtype=np.float32), rel], axis=0)  # row 0 = no mask
    per_scale = padded[labels + 1]  # (S, H, W, Q)
    return np.ascontiguousarray(per_scale.max(axis=0).transpose(2, 0, 1))


def other_classes(queries: Sequence[tuple[str, Sequence[str]]], class_names: Sequence[str]) -> list[str]:
    """The scene's classes that no query names: the extra candidates of the ``classes`` rule.

    Args:
        queries: ``(text, classes)`` of each query.
        class_names: Every ground-truth class of the scene.

    Returns:
        The classes in no query's ``classes`` and equal to no query's text, in the given order, without repeats.
    """
    named = {c for _, classes in queries for c in classes} | {text for text, _ in queries}
    return [c for c in dict.fromkeys(class_names) if c not in named]


def decide(
    relevance: np.ndarray,
    rule: str = DEFAULT_RULE,
    threshold: float = DEFAULT_THRESHOLD,
    num_queries: int | None = None,
) -> np.ndarray:
    """Predicted masks of every query from relevance images (see the module docstring).

    Args:
        relevance: float ``(Q + E, H, W)``: the ``Q`` queries, then ``E`` other classes.
        rule: One of :data:`RULES`.
        threshold: Relevance a pixel must exceed.
        num_queries: ``Q``; None: every row is a query (``E = 0``).

    Returns:
        bool ``(Q, H, W)``.

    Raises:
        ValueError: On an unknown rule, a relevance that is not 3-D or a ``num_queries`` out of range.
    """
    rel = np.asarray(relevance)
    if rel.ndim != 3:
        raise ValueError(f"relevance must be (Q, H, W), got {rel.shape}")
    if rule not in RULES:
        raise ValueError(f"rule must be one of {', '.join(RULES)}, got {rule!r}")
    queries = rel.shape[0] if num_queries is None else int(num_queries)
    if not 0 <= queries <= rel.shape[0]:
        raise ValueError(f"num_queries must be in 0..{rel.shape[0]} (rows of relevance), got {num_queries}")
    if rule == "threshold":
        return rel[:queries] > threshold
    candidates = rel if rule == "classes" else rel[:queries]
    if queries == 0:
        return np.zeros((0, *rel.shape[1:]), dtype=bool)
    best = np.argmax(candidates, axis=0)
    top = np.take_along_axis(candidates, best[None], axis=0)[0]
    return (np.arange(queries)[:, None, None] == best[None]) & (top > threshold)[None]


class Baseline2D:
    """Per-frame open-vocabulary segmentation from one frame's masks and mask features (no map)."""

    name = "2d"

    def __init__(
        self,
        embedder: Embedder,
        texts: Sequence[str],
        *,
        negatives: Sequence[str] = DEFAULT_NEGATIVES,
        num_scales: int = 3,
        min_area: int = 0,
    ) -> None:
        """Encode the queries once.

        Args:
            embedder: The embedder that made the mask features (its text side encodes the queries).
            texts: Query texts.
            negatives: Canonical negatives of the relevancy.
            num_scales: Number of label maps (O2V scales).
            min_area: Smallest mask area (pixels) kept in the label maps; 0 like the mapper, whose masks come
                already filtered by ``perception.min_mask_area`` (the runner's cache applies that filter).
        """
        from o2vmap.perception.relevancy import relevancy

        self._relevancy = relevancy
        self.texts = list(texts)
        self.text_features = embedder.encode_text(self.texts)
        self.negative_features = embedder.encode_text(list(negatives))
        self.num_scales = num_scales
        self.min_area = min_area

    def relevance(self, mask_set: MaskSet, features: np.ndarray) -> np.ndarray:
        """Relevance images of the queries for one frame.

        Args:
            mask_set: The frame's masks.
            features: float ``(M, D)`` mask features.

        Returns:
            float32 ``(Q, H, W)``.
        """
        labels = to_label_maps(mask_set, self.num_scales, min_area=self.min_area)
        if len(mask_set) == 0:
            return np.zeros((len(self.texts), *mask_set.image_shape), dtype=np.float32)
        rel = self._relevancy(features, self.text_features, self.negative_features)
        return pixel_relevance(labels, rel)

    def predict(
        self,
        mask_set: MaskSet,
        features: np.ndarray,
        rule: str = DEFAULT_RULE,
        threshold: float = DEFAULT_THRESHOLD,
        num_queries: int | None = None,
    ) -> np.ndarray:
        """Predicted masks for one frame: :func:`decide` on :meth:`relevance`.

        The first ``num_queries`` texts are the queries, the rest the other classes (None: all are queries).
        """
        return decide(self.relevance(mask_set, features), rule, threshold, num_queries)
