"""Automatic ("segment everything") masks for SAM-family models, batched and filtered at low resolution.

The fast path encodes the image once, decodes the point-grid prompts in batches, filters on the decoder's 256
x 256 low-resolution logits (predicted IoU, stability score, box NMS) and upsamples only the survivors to the
image size. ``reference=True`` runs segment-anything's own ``SamAutomaticMaskGenerator`` (full-resolution
filtering) on the same model instead; tests compare the two.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch
import torch.nn.functional as F

from o2vmap.perception.config import MaskGeneratorConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter, check_rgb

logger = logging.getLogger(__name__)

LOW_RES = 256
"""Side of the mask decoder's low-resolution logits."""


def point_grid(points_per_side: int, height: int, width: int) -> np.ndarray:
    """A regular ``n x n`` grid of pixel coordinates ``(x, y)`` at cell centres, float64 ``(n*n, 2)``."""
    offset = 1.0 / (2 * points_per_side)
    side = np.linspace(offset, 1 - offset, points_per_side)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs.reshape(-1) * width, ys.reshape(-1) * height], axis=1)


def stability_score(logits: torch.Tensor, threshold: float, offset: float) -> torch.Tensor:
    """IoU between the masks at ``threshold + offset`` and ``threshold - offset`` (SAM's stability score)."""
    inter = (logits > threshold + offset).flatten(1).sum(-1, dtype=torch.int32)
    union = (logits > threshold - offset).flatten(1).sum(-1, dtype=torch.int32)
    return inter.float() / union.clamp(min=1).float()


def masks_to_boxes_torch(masks: torch.Tensor) -> torch.Tensor:
    """Tight float boxes ``(N, 4)`` xyxy (exclusive max) of boolean ``(N, H, W)`` masks; zeros when empty."""
    n, h, w = masks.shape
    if n == 0:
        return torch.zeros(0, 4, device=masks.device)
    rows, cols = masks.any(2), masks.any(1)
    ar_h = torch.arange(h, device=masks.device)
    ar_w = torch.arange(w, device=masks.device)
    y0 = torch.where(rows, ar_h, h).amin(1)
    y1 = torch.where(rows, ar_h + 1, 0).amax(1)
    x0 = torch.where(cols, ar_w, w).amin(1)
    x1 = torch.where(cols, ar_w + 1, 0).amax(1)
    boxes = torch.stack([x0, y0, x1, y1], 1).float()
    return torch.where(rows.any(1, keepdim=True), boxes, torch.zeros_like(boxes))


class SamMaskGenerator(Segmenter):
    """Automatic masks from a segment-anything ``Sam`` model (any image encoder with the SAM interface)."""

    name = "sam"

    def __init__(self, model: torch.nn.Module, config: MaskGeneratorConfig, reference: bool = False) -> None:
        """Wrap a loaded model.

        Args:
            model: A ``segment_anything.modeling.Sam`` (eval mode, on its device and dtype).
            config: Generation parameters.
            reference: Use segment-anything's ``SamAutomaticMaskGenerator`` (slow, full-resolution filtering).
        """
        from segment_anything.utils.transforms import ResizeLongestSide

        self.model = model
        self.config = config
        self.reference = reference
        param = next(model.parameters())
        self.device, self.dtype = param.device, param.dtype
        self.points_per_side = config.points_per_side or (32 if self.device.type == "cuda" else 8)
        if self.points_per_side < 1 or config.points_per_batch < 1:
            raise ValueError("points_per_side and points_per_batch must be >= 1")
        self.transform = ResizeLongestSide(model.image_encoder.img_size)

    @torch.inference_mode()
    def embed_image(self, rgb: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        """Image embeddings ``(1, 256, 64, 64)`` and the resized input size ``(h, w)`` before padding."""
        resized = self.transform.apply_image(rgb)
        x = torch.as_tensor(resized, device=self.device).permute(2, 0, 1).contiguous()[None]
        input_size = (int(x.shape[-2]), int(x.shape[-1]))
        x = self.model.preprocess(x.float()).to(self.dtype)
        return self.model.image_encoder(x), input_size

    @torch.inference_mode()
    def decode_points(self, embeddings: torch.Tensor, points: np.ndarray, image_size: tuple[int, int]):
        """Low-resolution logits ``(N*K, 256, 256)`` and predicted IoUs ``(N*K,)`` of single-point prompts.

        Args:
            embeddings: Output of :meth:`embed_image`.
            points: ``(N, 2)`` pixel coordinates ``(x, y)`` in the original image.
            image_size: ``(H, W)`` of the original image.
        """
        coords = self.transform.apply_coords(points, image_size)
        coords_t = torch.as_tensor(coords, dtype=torch.float32, device=self.device)[:, None, :]
        labels = torch.ones(coords_t.shape[:2], dtype=torch.int64, device=self.device)
        sparse, dense = self.model.prompt_encoder(points=(coords_t, labels), boxes=None, masks=None)
        low_res, iou = self.model.mask_decoder(
            image_embeddings=embeddings,
            image_pe=self.model.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse.to(self.dtype),
            dense_prompt_embeddings=dense.to(self.dtype),
            multimask_output=self.config.multimask,
        )
        return low_res.flatten(0, 1).float(), iou.flatten().float()

    def segment(self, rgb: np.ndarray) -> MaskSet:
        """Segment everything; see :meth:`Segmenter.segment`. Scores are predicted IoU x stability score."""
        rgb = check_rgb(rgb)
        if self.reference:
            return self._segment_reference(rgb)
        return self._segment_fast(rgb)

    @torch.inference_mode()
    def _segment_fast(self, rgb: np.ndarray) -> MaskSet:
        cfg = self.config
        height, width = rgb.shape[:2]
        embeddings, input_size = self.embed_image(rgb)
        points = point_grid(self.points_per_side, height, width)
        logits_kept, iou_kept, stab_kept = [], [], []
        threshold = float(self.model.mask_threshold)
        for start in range(0, len(points), cfg.points_per_batch):
            logits, iou = self.decode_points(embeddings, points[start : start + cfg.points_per_batch], (height, width))
            keep = iou >= cfg.pred_iou_thresh
            logits, iou = logits[keep], iou[keep]
            stab = stability_score(logits, threshold, cfg.stability_score_offset)
            keep = stab >= cfg.stability_score_thresh
            logits_kept.append(logits[keep])
            iou_kept.append(iou[keep])
            stab_kept.append(stab[keep])
        logits = torch.cat(logits_kept)
        if len(logits) == 0:
            return MaskSet.empty(height, width)
        iou, stab = torch.cat(iou_kept), torch.cat(stab_kept)
        # valid (unpadded) part of the low-resolution logits
        scale = LOW_RES / self.model.image_encoder.img_size
        valid_h, valid_w = math.ceil(input_size[0] * scale), math.ceil(input_size[1] * scale)
        logits = logits[:, :valid_h, :valid_w]
        boxes = masks_to_boxes_torch(logits > threshold)
        boxes = boxes * torch.tensor([width / valid_w, height / valid_h] * 2, device=boxes.device)
        from torchvision.ops import nms

        keep = nms(boxes.float(), iou.float(), cfg.box_nms_thresh)
        logits, iou, stab = logits[keep], iou[keep], stab[keep]
        masks = []
        for start in range(0, len(logits), 16):  # upsample survivors only, a few at a time
            up = F.interpolate(logits[start : start + 16, None], (height, width), mode="bilinear", align_corners=False)
            masks.append((up[:, 0] > threshold).cpu())
        full = torch.cat(masks).numpy()
        mask_set = MaskSet.from_masks(full, (iou * stab).cpu().numpy())
        return _drop_small(mask_set, cfg.min_mask_region_area)

    def _segment_reference(self, rgb: np.ndarray) -> MaskSet:
        from segment_anything import SamAutomaticMaskGenerator

        cfg = self.config
        generator = SamAutomaticMaskGenerator(
            self.model,
            points_per_side=self.points_per_side,
            points_per_batch=cfg.points_per_batch,
            pred_iou_thresh=cfg.pred_iou_thresh,
            stability_score_thresh=cfg.stability_score_thresh,
            stability_score_offset=cfg.stability_score_offset,
            box_nms_thresh=cfg.box_nms_thresh,
            min_mask_region_area=0,
        )
        records = generator.generate(rgb)
        if not records:
            return MaskSet.empty(*rgb.shape[:2])
        masks = np.stack([r["segmentation"] for r in records])
        scores = np.array([r["predicted_iou"] * r["stability_score"] for r in records], dtype=np.float32)
        return _drop_small(MaskSet.from_masks(masks, scores), cfg.min_mask_region_area)


def _drop_small(mask_set: MaskSet, min_area: int) -> MaskSet:
    areas = mask_set.areas
    return mask_set.subset(areas >= max(1, min_area))
