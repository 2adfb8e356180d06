"""Evaluation: per-query 2D IoU, 3D voxel metrics, the per-frame ``2d`` baseline and the method runner.

- :mod:`~o2vmap.eval.metrics2d`: :class:`QueryIoU` (pooled per-query IoU over frames), :func:`scene_queries`,
  :func:`query_targets`, :func:`mask_iou`.
- :mod:`~o2vmap.eval.metrics3d`: :class:`VoxelVotes` (majority ground truth per leaf), :func:`semantic_scores`
  (mIoU, mAcc, fwIoU), :func:`evaluate_voxels`.
- :mod:`~o2vmap.eval.baseline2d`: :class:`Baseline2D` and :func:`decide`, the decision rule of every method.
- :mod:`~o2vmap.eval.cache`: perception computed once per frame and shared by all methods.
- :mod:`~o2vmap.eval.runner`: :func:`run_eval` with :class:`EvalConfig`; :mod:`~o2vmap.eval.report`: table, JSON.
"""

from __future__ import annotations

from o2vmap.eval.baseline2d import RULES, Baseline2D, decide, pixel_relevance
from o2vmap.eval.metrics2d import Query, QueryIoU, intersection_union, mask_iou, query_targets, scene_queries
from o2vmap.eval.metrics3d import PROMPT_TEMPLATE, VoxelVotes, evaluate_voxels, semantic_scores

__all__ = [
    "PROMPT_TEMPLATE",
    "RULES",
    "Baseline2D",
    "Query",
    "QueryIoU",
    "VoxelVotes",
    "decide",
    "evaluate_voxels",
    "intersection_union",
    "mask_iou",
    "pixel_relevance",
    "query_targets",
    "scene_queries",
    "semantic_scores",
]
