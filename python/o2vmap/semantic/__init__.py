"""Glue between perception and the core map: integration of masks, text queries and rendered relevance.

- :mod:`~o2vmap.semantic.integrate`: masks -> label maps -> ``VoxelMap.integrate_frame`` (queues, splitting,
  voting) and per-mask 3D points -> ``VoxelMap.observe_instances`` (retrieval map).
- :mod:`~o2vmap.semantic.queries`: text -> embedder text feature -> instances and per-leaf relevance (LERF
  relevancy against the canonical negatives).
- :mod:`~o2vmap.semantic.render`: per-pixel relevance of a view from weighted surface samples, and the boolean
  segmentation rule.

The mapper (:mod:`o2vmap.mapper`) is the only caller that wires these to a field and to perception models.
"""

from __future__ import annotations

from o2vmap.semantic.integrate import SemanticObservation, backproject_masks, integrate_observation
from o2vmap.semantic.queries import InstanceHit, TextEncoder, query_instances, voxel_relevance
from o2vmap.semantic.render import RelevanceSamples, composite_relevance, segment_mask

__all__ = [
    "InstanceHit",
    "RelevanceSamples",
    "SemanticObservation",
    "TextEncoder",
    "backproject_masks",
    "composite_relevance",
    "integrate_observation",
    "query_instances",
    "segment_mask",
    "voxel_relevance",
]
