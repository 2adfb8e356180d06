"""Automatic ("segment everything") masks for SAM-family models, batched and filtered at low resolution.

The fast path encodes the image once (torch, or the encoder's onnxruntime graph), decodes the point-grid
prompts in batches (:func:`~o2vmap.perception.sam_decoder.decode_shared` or its onnxruntime graph) over the
tokens that cover the image only (the padding's logits are never computed), filters on the decoder's
low-resolution logits (predicted IoU first, so only the kept masks are gathered; stability score; box NMS) and
upsamples only the survivors to the image size. ``reference=True`` runs segment-anything's own
``SamAutomaticMaskGenerator`` (full-resolution filtering) on the same model instead; tests compare the two.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from o2vmap.perception.config import MaskGeneratorConfig
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.sam_decoder import decode_shared
from o2vmap.perception.segmenter import Segmenter, check_rgb
from o2vmap.perception.threads import resolve_threads, torch_threads

logger = logging.getLogger(__name__)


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

    def __init__(
        self,
        model: torch.nn.Module,
        config: MaskGeneratorConfig,
        reference: bool = False,
        *,
        encoder: Callable[[torch.Tensor], torch.Tensor] | None = None,
        encoder_backend: str = "torch",
        pad_to_square: bool = True,
    ) -> None:
        """Wrap a loaded model.

        Args:
            model: A ``segment_anything.modeling.Sam`` (eval mode, on its device and dtype).
            config: Generation parameters.
            reference: Use segment-anything's ``SamAutomaticMaskGenerator`` (slow, full-resolution filtering).
            encoder: Runs the image encoder on a normalised ``(1, 3, H, W)`` tensor (e.g. an onnxruntime
                session); None: ``model.image_encoder``.
            encoder_backend: Name of ``encoder``'s runtime, for :meth:`threads`.
            pad_to_square: Pad the resized image to the encoder's square input (SAM's preprocessing). False:
                encode the resized image as it is (an encoder without absolute position embeddings only, such
                as TinyViT) and decode on its own token grid; the padding tokens are then neither computed
                nor attended to.

        Raises:
            ValueError: On an invalid setting (named).
        """
        from segment_anything.utils.transforms import ResizeLongestSide

        self.model = model
        self.config = config
        self.reference = reference
        param = next(model.image_encoder.parameters())
        self.device, self.dtype = param.device, param.dtype
        self.points_per_side = config.points_per_side or (32 if self.device.type == "cuda" else 8)
        self.points_per_batch = config.points_per_batch or (64 if self.device.type == "cuda" else 16)
        if self.points_per_side < 1 or self.points_per_batch < 1:
            raise ValueError("points_per_side and points_per_batch must be >= 1")
        self.img_size = int(model.image_encoder.img_size)
        self.grid_size = tuple(int(v) for v in model.prompt_encoder.image_embedding_size)
        """Token grid of the square padded input ``(img_size / 16, img_size / 16)``."""
        self.transform = ResizeLongestSide(self.img_size)
        self.pad_to_square = bool(pad_to_square)
        self._encoder = encoder if encoder is not None else model.image_encoder
        self.encoder_backend = encoder_backend
        self.session_threads = resolve_threads(config.threads, "threads")
        self._last_embedding: tuple[bytes, torch.Tensor, tuple[int, int]] | None = None
        self._grid_prompts: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self._onnx = None
        backend = config.decoder_backend
        if backend not in ("auto", "torch", "onnxruntime"):
            raise ValueError(f"decoder_backend must be auto, torch or onnxruntime, got {backend!r}")
        from o2vmap.perception.sam_onnx import OnnxSharedDecoder, onnxruntime_available

        on_cpu_fp32 = self.device.type == "cpu" and self.dtype == torch.float32
        if backend == "onnxruntime" and not on_cpu_fp32:
            raise ValueError("decoder_backend='onnxruntime' runs on the CPU in fp32 only")
        if config.decoder_int8 and (backend == "torch" or not on_cpu_fp32):
            raise ValueError(
                "decoder_int8 needs the onnxruntime decoder (decoder_backend auto or onnxruntime, CPU fp32)"
            )
        if backend == "onnxruntime" or config.decoder_int8:
            self._onnx = OnnxSharedDecoder(
                model.mask_decoder, config.onnx_cache_dir, self.session_threads, config.decoder_int8
            )
        elif backend == "auto" and on_cpu_fp32 and config.shared_decoder and onnxruntime_available():
            try:
                self._onnx = OnnxSharedDecoder(model.mask_decoder, config.onnx_cache_dir, self.session_threads)
            except (OSError, RuntimeError) as exc:  # e.g. a read-only cache folder
                logger.warning("onnxruntime decoder unavailable (%s); decoding with torch", exc)
        self.decoder_backend = "onnxruntime" if self._onnx is not None else "torch"

    def threads(self) -> dict[str, Any]:
        """Effective thread settings: torch's process-wide pool and each onnxruntime session's own."""

        def part(backend: str, runner: object) -> dict[str, Any]:
            if backend == "onnxruntime":
                return {"backend": backend, **runner.threads()}  # type: ignore[attr-defined]
            return {"backend": backend, "intra_op": int(torch.get_num_threads()), "shared_with_field": True}

        return {
            "torch": torch_threads(),
            "encoder": part(self.encoder_backend, self._encoder),
            "decoder": part(self.decoder_backend, self._onnx),
        }

    @torch.inference_mode()
    def embed_image(self, rgb: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        """Image embeddings ``(1, 256, h, w)`` and the resized input size ``(h, w)`` before padding.

        The token grid is ``(64, 64)`` for a 1024 encoder input padded to a square; without padding it is
        the resized image's own grid (e.g. ``(48, 64)`` for 4:3). The last image's embeddings are kept (keyed
        by a digest of its pixels), so segmenting or decoding the same frame again does not re-run the encoder.
        """
        digest = hashlib.blake2b(rgb.tobytes(), digest_size=16).digest() + repr(rgb.shape).encode()
        if self._last_embedding is not None and self._last_embedding[0] == digest:
            return self._last_embedding[1], self._last_embedding[2]
        resized = self.transform.apply_image(rgb)
        x = torch.as_tensor(resized, device=self.device).permute(2, 0, 1).contiguous()[None]
        input_size = (int(x.shape[-2]), int(x.shape[-1]))
        if self.pad_to_square:
            x = self.model.preprocess(x.float())
        else:
            x = (x.float() - self.model.pixel_mean) / self.model.pixel_std
        embeddings = self._encoder(x.to(self.dtype)).to(device=self.device, dtype=self.dtype)
        self._last_embedding = (digest, embeddings, input_size)
        return embeddings, input_size

    def valid_tokens(self, embeddings: torch.Tensor, input_size: tuple[int, int]) -> tuple[int, int]:
        """Tokens of the embedding grid that cover the resized image (the rest covers padding)."""
        gh, gw = int(embeddings.shape[-2]), int(embeddings.shape[-1])
        vh = math.ceil(input_size[0] * self.grid_size[0] / self.img_size)
        vw = math.ceil(input_size[1] * self.grid_size[1] / self.img_size)
        return min(gh, vh), min(gw, vw)

    def _prompts_for_grid(self, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Dense positional encoding and no-mask embedding ``(1, C, h, w)`` of a token grid (cached per grid).

        The grid's tokens are the top-left ones of the square padded input's grid, so the encoding is the
        square grid's, cropped.
        """
        if grid not in self._grid_prompts:
            pe = self.model.prompt_encoder.get_dense_pe()[:, :, : grid[0], : grid[1]]
            dense = self.model.prompt_encoder.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(1, -1, *grid)
            self._grid_prompts[grid] = (pe.to(self.dtype).contiguous(), dense.to(self.dtype).contiguous())
        return self._grid_prompts[grid]

    @torch.inference_mode()
    def _decode(
        self,
        embeddings: torch.Tensor,
        points: np.ndarray,
        image_size: tuple[int, int],
        valid: tuple[int, int] | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits ``(N, K, 4 vh, 4 vw)`` (float32) and predicted IoUs ``(N, K)`` of single-point prompts."""
        coords = self.transform.apply_coords(points, image_size)
        coords_t = torch.as_tensor(coords, dtype=torch.float32, device=self.device)[:, None, :]
        labels = torch.ones(coords_t.shape[:2], dtype=torch.int64, device=self.device)
        sparse, _ = self.model.prompt_encoder(points=(coords_t, labels), boxes=None, masks=None)
        grid = (int(embeddings.shape[-2]), int(embeddings.shape[-1]))
        image_pe, dense = self._prompts_for_grid(grid)
        vh, vw = grid if valid is None else valid
        multimask = self.config.multimask
        if self._onnx is not None:
            low_res, iou = self._onnx(embeddings, image_pe, sparse, dense, multimask, (vh, vw))
        elif self.config.shared_decoder:
            low_res, iou = decode_shared(
                self.model.mask_decoder, embeddings, image_pe, sparse.to(self.dtype), dense, multimask, (vh, vw)
            )
        else:
            low_res, iou = self.model.mask_decoder(
                image_embeddings=embeddings,
                image_pe=image_pe,
                sparse_prompt_embeddings=sparse.to(self.dtype),
                dense_prompt_embeddings=dense.expand(len(sparse), -1, -1, -1),
                multimask_output=multimask,
            )
            low_res = low_res[:, :, : 4 * vh, : 4 * vw]
        return low_res.float(), iou.float()

    def decode_points(
        self,
        embeddings: torch.Tensor,
        points: np.ndarray,
        image_size: tuple[int, int],
        valid: tuple[int, int] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Low-resolution logits ``(N*K, 4 vh, 4 vw)`` and predicted IoUs ``(N*K,)`` of single-point prompts.

        Args:
            embeddings: Output of :meth:`embed_image`.
            points: ``(N, 2)`` pixel coordinates ``(x, y)`` in the original image.
            image_size: ``(H, W)`` of the original image.
            valid: Token region ``(vh, vw)`` to decode (see :meth:`valid_tokens`); None: the whole grid.
        """
        low_res, iou = self._decode(embeddings, points, image_size, valid)
        return low_res.flatten(0, 1), iou.flatten()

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
        valid = self.valid_tokens(embeddings, input_size)
        # low-resolution pixels of the image proper (the decoder upsamples each token 4 x)
        low_h = min(4 * valid[0], math.ceil(input_size[0] * 4 * self.grid_size[0] / self.img_size))
        low_w = min(4 * valid[1], math.ceil(input_size[1] * 4 * self.grid_size[1] / self.img_size))
        points = point_grid(self.points_per_side, height, width)
        logits_kept, iou_kept, stab_kept = [], [], []
        threshold = float(self.model.mask_threshold)
        for start in range(0, len(points), self.points_per_batch):
            logits, iou = self._decode(
                embeddings, points[start : start + self.points_per_batch], (height, width), valid
            )
            keep = iou >= cfg.pred_iou_thresh  # (N, K): gather only the kept masks
            logits, iou = logits[keep][:, :low_h, :low_w], iou[keep]
            stab = stability_score(logits, threshold, cfg.stability_score_offset)
            keep = stab >= cfg.stability_score_thresh
            logits_kept.append(logits[keep])
            iou_kept.append(iou[keep])
            stab_kept.append(stab[keep])
        logits = torch.cat(logits_kept)
        if len(logits) == 0:
            return MaskSet.empty(height, width)
        iou, stab = torch.cat(iou_kept), torch.cat(stab_kept)
        boxes = masks_to_boxes_torch(logits > threshold)
        boxes = boxes * torch.tensor([width / low_w, height / low_h] * 2, device=boxes.device)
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
            points_per_batch=self.points_per_batch,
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
