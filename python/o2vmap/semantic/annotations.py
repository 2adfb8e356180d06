"""Queries that see annotations: the fusion of instance features and annotation texts (a pure function).

An annotation is a text learned about one instance (e.g. a vision-language model's caption of its rendered view:
"a world map on a wall display"), embedded by the map's text encoder. A query then has two kinds of evidence
about an instance: its fused feature (an image feature: mask crops) and its annotations' embeddings (text
features). Cosines of the two kinds are not comparable (CLIP's image-text cosines sit near 0.25-0.3, its text-text
cosines near 0.7-0.9 even for unrelated phrases), so the fusion compares LERF relevancies, which measure each
feature against the canonical negatives of its own kind and put both on one scale (0.5 = no better than "object",
"things", "stuff", "texture"):

- ``r_inst(i)``: relevancy of instance i's feature to the query; ``r_ann(i)``: the largest relevancy of i's
  annotations' embeddings to the query (the annotation that gives it is i's *matching annotation*).
- The annotation *matches* the query for instance i when ``r_ann(i) > max(r_inst(i), FOUND_RELEVANCY)``: it says
  more about the query than the instance's own feature and more than the negatives. Then i's relevancy is
  ``r_ann(i)`` and ``matched = "annotation"``; otherwise it is ``r_inst(i)`` and ``matched = "instance"``.
- Order: the instance-matched hits keep the map's cosine order (so with no matching annotation the answer is
  exactly the map's); each annotation-matched instance goes before the first instance-matched hit of lower
  relevancy (a merge of the two lists, the annotation-matched ones by descending relevancy, ties by id).

Known limit: a caption naming another object ("a tray with a mug on it") makes the tray match "mug"; with CLIP it
can then rank above the mug itself, whose image relevancy is often only a little above 0.5.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.perception.relevancy import relevancy
from o2vmap.semantic.queries import InstanceHit

FOUND_RELEVANCY = 0.5
"""A relevancy above this beats the canonical negatives (an annotation must beat them to match)."""
MATCHED_INSTANCE = "instance"
"""``FusedHit.matched`` of a hit answered by the instance's own feature."""
MATCHED_ANNOTATION = "annotation"
"""``FusedHit.matched`` of a hit answered by one of its annotations."""


@dataclass(frozen=True)
class FusedHit:
    """One instance answering a query, with which evidence answered it."""

    hit: InstanceHit
    """The instance side: ``score`` = cosine of its feature with the query, ``relevancy`` = ``r_inst``."""
    relevancy: float
    """The fused relevancy: ``r_ann`` when ``matched`` is ``"annotation"``, else ``r_inst``."""
    matched: str
    """``"instance"`` or ``"annotation"``."""
    annotation_index: int | None = None
    """Index (into the annotation arrays) of the instance's best annotation for the query; None without one."""
    annotation_relevancy: float | None = None
    """``r_ann``: relevancy of that annotation (None without annotations)."""
    annotation: str | None = None
    """The text of that annotation (when the caller gave the texts)."""

    @property
    def id(self) -> int:
        """Instance id."""
        return self.hit.id

    def to_json(self) -> dict[str, Any]:
        """The instance hit's JSON with the fused fields.

        Adds ``relevancy`` (fused), ``instance_relevancy``, ``matched``, ``annotation`` (text) and
        ``annotation_relevancy``.
        """
        r_ann = self.annotation_relevancy
        return self.hit.to_json() | {
            "relevancy": _json_float(self.relevancy),
            "instance_relevancy": _json_float(self.hit.relevancy),
            "matched": self.matched,
            "annotation": self.annotation,
            "annotation_relevancy": None if r_ann is None else _json_float(r_ann),
        }


def instance_hits(hits: Sequence[InstanceHit], top_k: int | None = None) -> list[FusedHit]:
    """Hits answered by the instance features alone (no annotations), in their order."""
    out = [FusedHit(h, float(h.relevancy), MATCHED_INSTANCE) for h in hits]
    return out if top_k is None else out[: int(top_k)]


def fuse_annotations(
    hits: Sequence[InstanceHit],
    table: Mapping[str, np.ndarray] | None,
    annotation_object_ids: np.ndarray,
    annotation_features: np.ndarray,
    text_feature: np.ndarray,
    negative_features: np.ndarray,
    top_k: int,
    annotation_texts: Sequence[str] | None = None,
) -> list[FusedHit]:
    """Fuse a query's instance hits with the instances' annotations (the rule is in the module docstring).

    Args:
        hits: The map's hits for the query, best first (cosine order), e.g. :func:`~o2vmap.semantic.queries.
            query_instances` with the same ``top_k``.
        table: The instance table (:meth:`VoxelMap.instances`: ``ids``, ``features``, ``centroids``, ``extent_min``,
            ``extent_max``; row i is instance i), used for annotated instances that are not among ``hits``; None
            when there are no annotations.
        annotation_object_ids: int ``(A,)`` instance id of each annotation.
        annotation_features: float ``(A, D)`` text-encoder features of the annotations.
        text_feature: float ``(D,)`` the query's text feature.
        negative_features: float ``(K, D)`` the canonical negatives' features.
        top_k: Most hits returned, >= 1.
        annotation_texts: The annotations' texts (``FusedHit.annotation`` then names the matching one).

    Returns:
        At most ``top_k`` fused hits, best first. Annotations of ids missing from the table are ignored.

    Raises:
        ValueError: ``top_k`` < 1, or arrays of mismatched shapes (the message names the argument).
    """
    if int(top_k) < 1:
        raise ValueError(f"top_k: expected >= 1, got {top_k}")
    ann_ids = np.asarray(annotation_object_ids, np.int64).reshape(-1)
    ann_feats = np.asarray(annotation_features, np.float32)
    if ann_ids.size == 0:
        return instance_hits(hits, top_k)
    if ann_feats.ndim != 2 or ann_feats.shape[0] != ann_ids.size:
        raise ValueError(
            f"annotation_features: expected ({ann_ids.size}, D), one row per annotation id, got {ann_feats.shape}"
        )
    if annotation_texts is not None and len(annotation_texts) != ann_ids.size:
        raise ValueError(f"annotation_texts: expected {ann_ids.size} texts, got {len(annotation_texts)}")
    texts = list(annotation_texts) if annotation_texts is not None else [None] * ann_ids.size
    if table is None:
        raise ValueError("table: the instance table is needed when there are annotations")
    text = np.asarray(text_feature, np.float32).reshape(1, -1)
    ann_rel = relevancy(ann_feats, text, negative_features)[:, 0]
    best: dict[int, int] = {}  # instance id -> index of its best annotation
    for index in np.lexsort((np.arange(ann_ids.size), -ann_rel)):  # highest relevancy first, then oldest
        best.setdefault(int(ann_ids[index]), int(index))
    table_ids = np.asarray(table["ids"], np.int64).reshape(-1)
    row_of = {int(i): r for r, i in enumerate(table_ids)}
    by_id = {h.id: h for h in hits}
    matched: list[FusedHit] = []
    annotated_hits: dict[int, FusedHit] = {}
    for ident in sorted(best):
        if ident not in row_of:
            continue
        hit = by_id.get(ident) or _table_hit(table, row_of[ident], text, negative_features)
        index = best[ident]
        r_ann = float(ann_rel[index])
        r_inst = float(hit.relevancy) if math.isfinite(hit.relevancy) else 0.0
        if r_ann > max(r_inst, FOUND_RELEVANCY):
            matched.append(FusedHit(hit, r_ann, MATCHED_ANNOTATION, index, r_ann, texts[index]))
        else:
            annotated_hits[ident] = FusedHit(hit, float(hit.relevancy), MATCHED_INSTANCE, index, r_ann, texts[index])
    matched.sort(key=lambda f: (-f.relevancy, f.id))
    taken = {f.id for f in matched}
    plain = [annotated_hits.get(h.id) or FusedHit(h, float(h.relevancy), MATCHED_INSTANCE) for h in hits]
    plain = [f for f in plain if f.id not in taken]
    out: list[FusedHit] = []
    a = b = 0
    while len(out) < int(top_k) and (a < len(matched) or b < len(plain)):
        if a < len(matched) and (b >= len(plain) or matched[a].relevancy >= _rank_relevancy(plain[b])):
            out.append(matched[a])
            a += 1
        else:
            out.append(plain[b])
            b += 1
    return out


def _rank_relevancy(fused: FusedHit) -> float:
    """The relevancy an instance-matched hit is compared with in the merge (NaN counts as 0)."""
    return fused.relevancy if math.isfinite(fused.relevancy) else 0.0


def _table_hit(
    table: Mapping[str, np.ndarray], row: int, text: np.ndarray, negative_features: np.ndarray
) -> InstanceHit:
    """An :class:`InstanceHit` for one row of the instance table (cosine and relevancy computed here)."""
    feature = np.asarray(table["features"][row], np.float32)
    norm = float(np.linalg.norm(feature)) * float(np.linalg.norm(text))
    score = float(feature @ text[0]) / norm if norm > 0 else 0.0
    rel = float(relevancy(feature[None, :], text, negative_features)[0, 0])
    return InstanceHit(
        int(table["ids"][row]),
        score,
        np.asarray(table["centroids"][row], np.float32).copy(),
        np.asarray(table["extent_min"][row], np.float32).copy(),
        np.asarray(table["extent_max"][row], np.float32).copy(),
        rel,
    )


def _json_float(value: float) -> float | None:
    """A JSON-safe float (None for NaN / infinity)."""
    value = float(value)
    return value if math.isfinite(value) else None
