"""MobileSAM speed variants against the float baseline on real frames, in one process (``bench perception --variants``).

The baseline is the previous CPU pipeline: the torch TinyViT encoder at 1024 (padded square) and the previous
shared-image decoder graph (:mod:`o2vmap.reference.sam_decoder`) in onnxruntime. Every variant segments the
same frames, interleaved frame by frame (so load changes on a shared machine hit all of them alike), after one
untimed warm-up; its masks are compared with the baseline's: for each baseline mask the best IoU among the
variant's masks (and the other way round), and the number of masks. A variant *passes* when both mean matched
IoUs reach ``iou_bound`` and its mask count is within ``count_tolerance`` of the baseline's.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from o2vmap.perception.config import MobileSamConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.mobilesam import MobileSamSegmenter
from o2vmap.perception.onnx_model import OnnxModel, as_numpy
from o2vmap.reference import sam_decoder as reference_decoder

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "torch": {"encoder_backend": "torch", "decoder_backend": "torch"},
    "nopad": {"pad_to_square": False},
    "enc768": {"encoder_size": 768},
    "enc640": {"encoder_size": 640},
    "enc512": {"encoder_size": 512},
    "enc-int8": {"encoder_int8": True},
    "dec-int8": {"decoder_int8": True},
    "int8": {"encoder_int8": True, "decoder_int8": True},
    "nopad-int8": {"pad_to_square": False, "encoder_int8": True, "decoder_int8": True},
    "nopad-encint8": {"pad_to_square": False, "encoder_int8": True},
    "nopad-encint8-896": {"pad_to_square": False, "encoder_int8": True, "encoder_size": 896},
    "nopad-encint8-832": {"pad_to_square": False, "encoder_int8": True, "encoder_size": 832},
}
"""Variant name -> MobileSAM config fields changed from the defaults (``default``: this version's CPU path)."""

IOU_BOUND = 0.85
COUNT_TOLERANCE = 0.2


class _PreviousDecoder(nn.Module):
    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, emb: torch.Tensor, pe: torch.Tensor, sparse: torch.Tensor, dense: torch.Tensor):
        return reference_decoder.decode_shared_previous(self.decoder, emb, pe, sparse, dense, None)


class PreviousOnnxDecoder:
    """The previous decoder graph (fixed 64 x 64 grid, whole-grid upscaling) with the current call contract."""

    def __init__(self, decoder: nn.Module, cache_dir: str | None, threads: int) -> None:
        """Export (once per machine) and open the session."""
        c = decoder.transformer_dim
        emb = torch.zeros(1, c, 64, 64)
        self.model = OnnxModel(
            _PreviousDecoder(decoder),
            "sam_shared_decoder_previous",
            (emb, emb.clone(), torch.zeros(4, 2, c), emb.clone()),
            ("image_embeddings", "image_pe", "sparse", "dense"),
            ("masks", "iou"),
            {"sparse": {0: "prompts"}, "masks": {0: "prompts"}, "iou": {0: "prompts"}},
            sources=(reference_decoder.__file__,),
            cache_dir=cache_dir,
            threads=threads,
        )

    def __call__(self, emb, pe, sparse, dense, multimask_output: bool, valid=None):
        """Masks of the whole grid, cropped to ``valid`` afterwards (as the previous pipeline did)."""
        masks, iou = self.model(as_numpy(emb), as_numpy(pe), as_numpy(sparse), as_numpy(dense[:1]))
        sl = slice(1, None) if multimask_output else slice(0, 1)
        if valid is not None:
            masks = masks[:, :, : 4 * valid[0], : 4 * valid[1]]
        return torch.from_numpy(masks)[:, sl], torch.from_numpy(iou)[:, sl]

    def threads(self) -> dict[str, Any]:
        """The session's effective thread settings."""
        return self.model.threads()


class BaselineSegmenter(MobileSamSegmenter):
    """The previous CPU default: torch encoder, previous decoder graph in onnxruntime."""

    name = "mobilesam-baseline"

    def __init__(self, config: MobileSamConfig) -> None:
        """Build on ``config`` with the torch encoder and the previous decoder graph."""
        fields = {**config.__dict__, "encoder_backend": "torch", "decoder_backend": "torch"}
        fields.update(encoder_int8=False, decoder_int8=False, encoder_size=1024, pad_to_square=True)
        super().__init__(MobileSamConfig(**fields))
        self._onnx = PreviousOnnxDecoder(self.model.mask_decoder, self.config.onnx_cache_dir, self.session_threads)
        self.decoder_backend = "onnxruntime"


def matched_iou(reference: MaskSet, other: MaskSet) -> np.ndarray:
    """For each mask of ``reference``, its best IoU with a mask of ``other`` (0 when ``other`` is empty)."""
    if len(reference) == 0:
        return np.zeros(0)
    if len(other) == 0:
        return np.zeros(len(reference))
    a = reference.masks.reshape(len(reference), -1).astype(np.float32)
    b = other.masks.reshape(len(other), -1).astype(np.float32)
    inter = a @ b.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    return (inter / np.maximum(union, 1.0)).max(axis=1)


def downscale(rgb: np.ndarray, max_side: int) -> np.ndarray:
    """The copy the mapper segments: longer side at most ``max_side`` (area interpolation); 0: unchanged."""
    height, width = rgb.shape[:2]
    if not max_side or max(height, width) <= max_side:
        return rgb
    scale = max_side / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def compare_variants(
    frames: Sequence[np.ndarray],
    names: Sequence[str],
    base_config: MobileSamConfig,
    iou_bound: float = IOU_BOUND,
    count_tolerance: float = COUNT_TOLERANCE,
) -> tuple[dict[str, Any], list[MaskSet]]:
    """Time the baseline and each variant on the same frames and compare their masks.

    Args:
        frames: uint8 ``(H, W, 3)`` images (already downscaled as the mapper would).
        names: Keys of :data:`VARIANTS`.
        base_config: Settings shared by all (points per side, threads, cache folder).
        iou_bound: Smallest mean matched IoU (both ways) of a passing variant.
        count_tolerance: Largest relative difference of the mask count of a passing variant.

    Returns:
        The summary and the baseline's masks of each frame. The summary is
        ``{"baseline": row, "variants": {name: row}}``; a row has ``ms_per_frame`` (wall), ``cpu_ms_per_frame``
        (process CPU), ``masks_per_frame``, ``threads``; variant rows add ``speedup`` and ``cpu_speedup``
        (baseline / variant), ``mean_matched_iou`` (baseline masks), ``mean_matched_iou_reverse`` (variant
        masks), ``mask_count_ratio`` and ``passes``.

    Raises:
        ValueError: On an unknown variant name or no frames.
    """
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant {unknown[0]!r}; choose from {', '.join(VARIANTS)}")
    if not frames:
        raise ValueError("frames: expected at least one frame")
    segmenters: dict[str, MobileSamSegmenter] = {"baseline": BaselineSegmenter(base_config)}
    for name in names:
        segmenters[name] = MobileSamSegmenter(MobileSamConfig(**{**base_config.__dict__, **VARIANTS[name]}))
    warm = np.ascontiguousarray(frames[0][:, ::-1])  # other pixels than any timed frame: no embedding memo hit
    for seg in segmenters.values():
        seg.segment(warm)
    wall = {n: 0.0 for n in segmenters}
    cpu = {n: 0.0 for n in segmenters}
    masks: dict[str, list[MaskSet]] = {n: [] for n in segmenters}
    for rgb in frames:
        for name, seg in segmenters.items():
            t, c = time.perf_counter(), time.process_time()
            masks[name].append(seg.segment(rgb))
            wall[name] += time.perf_counter() - t
            cpu[name] += time.process_time() - c
    n = len(frames)

    def row(name: str) -> dict[str, Any]:
        return {
            "ms_per_frame": round(wall[name] / n * 1000.0, 1),
            "cpu_ms_per_frame": round(cpu[name] / n * 1000.0, 1),
            "masks_per_frame": round(sum(len(m) for m in masks[name]) / n, 2),
            "threads": segmenters[name].threads(),
        }

    base_count = sum(len(m) for m in masks["baseline"])
    out: dict[str, Any] = {"baseline": row("baseline"), "variants": {}}
    for name in names:
        r = row(name)
        forward = np.concatenate([matched_iou(b, v) for b, v in zip(masks["baseline"], masks[name], strict=True)])
        reverse = np.concatenate([matched_iou(v, b) for b, v in zip(masks["baseline"], masks[name], strict=True)])
        count = sum(len(m) for m in masks[name])
        ratio = count / base_count if base_count else float("nan")
        mean_f = float(forward.mean()) if forward.size else float("nan")
        mean_r = float(reverse.mean()) if reverse.size else float("nan")
        r.update(
            speedup=round(wall["baseline"] / max(wall[name], 1e-9), 2),
            cpu_speedup=round(cpu["baseline"] / max(cpu[name], 1e-9), 2),
            mean_matched_iou=round(mean_f, 3),
            mean_matched_iou_reverse=round(mean_r, 3),
            mask_count_ratio=round(ratio, 3),
            passes=bool(min(mean_f, mean_r) >= iou_bound and abs(ratio - 1.0) <= count_tolerance),
        )
        out["variants"][name] = r
    return out, masks["baseline"]


def compare_conse(frames: Sequence[np.ndarray], mask_sets: Sequence[MaskSet], threads: int) -> dict[str, Any]:
    """ConSE's classifier in torch against onnxruntime on the same masks: ms per mask and feature difference.

    Args:
        frames: Full-resolution uint8 images.
        mask_sets: Masks of each frame at its resolution (frames without masks are skipped).
        threads: Intra-op threads of the onnxruntime session (torch uses its process-wide setting).

    Returns:
        ``{"torch": {"ms_per_mask", "cpu_ms_per_mask"}, "onnxruntime": {..., "speedup", "cpu_speedup",
        "max_abs_diff"}, "masks": count}``.
    """
    from o2vmap.perception import make_embedder

    pairs = [(f, m) for f, m in zip(frames, mask_sets, strict=True) if len(m)]
    if not pairs:
        raise ValueError("mask_sets: no frame has masks to embed")
    embedders = {
        "torch": make_embedder("conse", backend="torch"),
        "onnxruntime": make_embedder("conse", backend="onnxruntime", threads=threads),
    }
    for e in embedders.values():
        e.encode_masks(*pairs[0])  # warm-up
    wall = dict.fromkeys(embedders, 0.0)
    cpu = dict.fromkeys(embedders, 0.0)
    feats: dict[str, list[np.ndarray]] = {k: [] for k in embedders}
    for rgb, ms in pairs:
        for name, e in embedders.items():
            t, c = time.perf_counter(), time.process_time()
            feats[name].append(e.encode_masks(rgb, ms)[0])
            wall[name] += time.perf_counter() - t
            cpu[name] += time.process_time() - c
    count = sum(len(m) for _, m in pairs)
    out: dict[str, Any] = {"masks": count}
    for name in embedders:
        out[name] = {
            "ms_per_mask": round(wall[name] / count * 1000.0, 2),
            "cpu_ms_per_mask": round(cpu[name] / count * 1000.0, 2),
            "threads": embedders[name].threads(),
        }
    diff = max(float(np.abs(a - b).max()) for a, b in zip(feats["torch"], feats["onnxruntime"], strict=True))
    out["onnxruntime"].update(
        speedup=round(wall["torch"] / max(wall["onnxruntime"], 1e-9), 2),
        cpu_speedup=round(cpu["torch"] / max(cpu["onnxruntime"], 1e-9), 2),
        max_abs_diff=diff,
    )
    return out
