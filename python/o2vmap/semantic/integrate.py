"""Masks of one frame into the core map in one core call: label maps (voxels) and mask pixels (instances)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from o2vmap.perception.masks import MaskSet, to_label_maps


@dataclass
class SemanticObservation:
    """What perception produced for one frame."""

    masks: MaskSet
    """The frame's masks at the frame's resolution (already filtered)."""
    features: np.ndarray
    """float32 ``(M, D)`` unit-norm language feature of each mask."""
    confidence: np.ndarray
    """float32 ``(M,)`` confidence of each feature, in ``[0, 1]``."""
    seconds_segment: float = 0.0
    """Wall time of segmentation."""
    seconds_embed: float = 0.0
    """Wall time of embedding."""

    def __post_init__(self) -> None:
        """Check that features and confidence have one row per mask (ValueError naming the field)."""
        m = len(self.masks)
        self.features = np.ascontiguousarray(self.features, dtype=np.float32)
        self.confidence = np.ascontiguousarray(self.confidence, dtype=np.float32).reshape(-1)
        if self.features.ndim != 2 or self.features.shape[0] != m:
            raise ValueError(f"features: expected ({m}, D) for {m} masks, got shape {self.features.shape}")
        if self.confidence.shape != (m,):
            raise ValueError(f"confidence: expected ({m},), got shape {self.confidence.shape}")


def backproject_masks(
    masks: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    stride: int = 1,
    depth_min: float = 0.05,
    depth_max: float = 12.0,
) -> tuple[np.ndarray, np.ndarray]:
    """World points of each mask's valid-depth pixels, in CSR form.

    Pixels are taken on a ``stride`` grid (``u % stride == 0`` and ``v % stride == 0``); the pixel ``(u, v)`` has
    its center at integer coordinates (the core's convention), so it maps to ``T_wc [(u - cx) z / fx,
    (v - cy) z / fy, z, 1]``.

    Args:
        masks: bool ``(M, H, W)``.
        depth: float32 ``(H, W)`` meters; pixels outside ``[depth_min, depth_max]`` or non-finite are skipped.
        K: ``(3, 3)`` intrinsics.
        pose: ``(4, 4)`` camera-to-world.
        stride: Pixel subsampling step, >= 1.
        depth_min: Nearest depth used.
        depth_max: Farthest depth used.

    Returns:
        ``(offsets (M + 1,) int64, points (N, 3) float32)``: mask ``m`` owns ``points[offsets[m]:offsets[m+1]]``.

    Raises:
        ValueError: Shapes that do not match, or ``stride`` < 1.
    """
    masks = np.asarray(masks, dtype=bool)
    depth = np.asarray(depth, dtype=np.float32)
    if masks.ndim != 3 or masks.shape[1:] != depth.shape:
        raise ValueError(f"masks: expected (M, {depth.shape[0]}, {depth.shape[1]}) to match depth, got {masks.shape}")
    if int(stride) < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    stride = int(stride)
    K = np.asarray(K, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected (3, 3), got {K.shape}")
    if pose.shape != (4, 4):
        raise ValueError(f"pose: expected (4, 4), got {pose.shape}")
    d = depth[::stride, ::stride]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= depth_min) & (d <= depth_max)
    m, v, u = np.nonzero(masks[:, ::stride, ::stride] & valid[None])
    z = d[v, u].astype(np.float64)
    v = v * stride
    u = u * stride
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    counts = np.bincount(m, minlength=masks.shape[0])
    offsets = np.zeros(masks.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return offsets, np.ascontiguousarray(world, dtype=np.float32)


def mask_pixel_csr(masks: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices ``v * W + u`` of each mask on a ``stride`` grid, in CSR form (row-major within a mask).

    Args:
        masks: bool ``(M, H, W)``.
        stride: Keep pixels with ``u % stride == 0`` and ``v % stride == 0``, >= 1.

    Returns:
        ``(offsets (M + 1,) int64, pixels (P,) int64)``: mask ``m`` owns ``pixels[offsets[m]:offsets[m + 1]]``.

    Raises:
        ValueError: ``masks`` is not 3-D or ``stride`` < 1.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks: expected (M, H, W), got shape {masks.shape}")
    if int(stride) < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    stride = int(stride)
    count, _, width = masks.shape
    grid = masks[:, ::stride, ::stride]
    grid_h, grid_w = grid.shape[1:]
    flat = np.flatnonzero(grid)  # mask-major, then row-major: the order of the instance points
    owner, cell = np.divmod(flat, grid_h * grid_w)
    v, u = np.divmod(cell, grid_w)
    pixels = v * (stride * width) + u * stride
    offsets = np.zeros(count + 1, dtype=np.int64)
    np.cumsum(np.bincount(owner, minlength=count), out=offsets[1:])
    return offsets, pixels.astype(np.int64, copy=False)


def integrate_observation(
    voxel_map: Any,
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    observation: SemanticObservation,
    frame_index: int,
    point_stride: int = 2,
) -> tuple[dict[str, Any], np.ndarray]:
    """Integrate one frame's masks into the feature queues and the retrieval map, in one core call.

    The masks become ``num_scales`` label maps (each pixel keeps its best masks by score), which the core
    back-projects through ``depth`` into voxels (allocation, adaptive splitting, one vote per voxel, scale and
    mask). From the same back-projection, each mask's valid-depth pixels (on a ``point_stride`` grid) become its
    instance candidate's 3D points (``VoxelMap.integrate_semantic_frame``).

    Args:
        voxel_map: The core ``o2vmap._core.VoxelMap``.
        depth: float32 ``(H, W)`` meters.
        K: ``(3, 3)`` intrinsics.
        pose: ``(4, 4)`` camera-to-world.
        observation: The frame's masks and features.
        frame_index: Frame number stored with the votes and instances.
        point_stride: Pixel step of the instance points.

    Returns:
        ``(stats, instance_ids)``: the core's integration counters (including ``instances_observed``,
        ``instances_new``, ``instances_merged`` and the memory budget's ``budget_*`` counters) plus ``masks``; and
        the instance id of each mask (-1 where the mask had too few 3D points or the budget refused a new instance).
    """
    cfg = voxel_map.config
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    K32 = np.ascontiguousarray(K, dtype=np.float32)
    T32 = np.ascontiguousarray(pose, dtype=np.float32)
    labels = to_label_maps(observation.masks, num_scales=int(cfg["num_scales"]), min_area=0)
    offsets, pixels = mask_pixel_csr(observation.masks.masks, point_stride)
    stats, ids, _ = voxel_map.integrate_semantic_frame(
        depth,
        K32,
        T32,
        labels,
        observation.features,
        observation.confidence,
        offsets,
        pixels,
        int(point_stride),
        int(frame_index),
    )
    stats = dict(stats)
    stats["masks"] = len(observation.masks)
    return stats, ids
