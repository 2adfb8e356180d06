"""The shared-image SAM mask decoder exported to ONNX and run with onnxruntime (faster than torch on CPU).

One graph (of :func:`o2vmap.perception.sam_decoder.decode_shared`, all 4 mask outputs) serves every prompt
count, embedding grid and valid region: those axes are dynamic. It is exported once per machine into the
cache folder (see :mod:`o2vmap.perception.onnx_model`), optionally quantised to int8.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from o2vmap.perception import sam_decoder
from o2vmap.perception.onnx_model import OnnxModel, as_numpy, default_cache_dir, onnxruntime_available
from o2vmap.perception.sam_decoder import decode_shared

__all__ = ["OnnxSharedDecoder", "default_cache_dir", "onnxruntime_available"]

EXPORT_GRID = (64, 48)
"""Embedding grid traced for the export (any grid runs; a non-square one keeps height and width distinct)."""
PROMPTS_PER_RUN = 16
"""Prompts decoded per onnxruntime run: the decoder's working memory grows with them (on a 640x480 frame 64 at once
took about 2 GB at their peak, 16 about 0.5 GB, at the same speed; ``o2vmap bench memory``)."""


class _SharedDecoder(nn.Module):
    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(
        self, emb: torch.Tensor, pe: torch.Tensor, sparse: torch.Tensor, dense: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # ``valid`` carries the valid token region in its shape only (a dynamic axis pair of the graph)
        return decode_shared(self.decoder, emb, pe, sparse, dense, None, valid=(valid.shape[0], valid.shape[1]))


class OnnxSharedDecoder:
    """onnxruntime session of the shared-image decoder of one SAM model (CPU, fp32 or int8)."""

    def __init__(self, decoder: nn.Module, cache_dir: str | None = None, threads: int = 1, int8: bool = False) -> None:
        """Export (once per machine) and open the session.

        Args:
            decoder: The model's ``MaskDecoder`` (fp32).
            cache_dir: Where exported graphs are kept; None means :func:`default_cache_dir`.
            threads: onnxruntime intra-op threads.
            int8: Run the dynamically int8-quantised graph.
        """
        c = decoder.transformer_dim
        gh, gw = EXPORT_GRID
        emb = torch.zeros(1, c, gh, gw)
        grid = {2: "grid_h", 3: "grid_w"}
        self.model = OnnxModel(
            _SharedDecoder(decoder),
            "sam_shared_decoder",
            (emb, emb.clone(), torch.zeros(4, 2, c), emb.clone(), torch.zeros(gh - 1, gw - 1)),
            ("image_embeddings", "image_pe", "sparse", "dense", "valid"),
            ("masks", "iou"),
            {
                "image_embeddings": grid,
                "image_pe": grid,
                "dense": grid,
                "sparse": {0: "prompts", 1: "prompt_tokens"},
                "valid": {0: "valid_h", 1: "valid_w"},
                "masks": {0: "prompts", 2: "mask_h", 3: "mask_w"},
                "iou": {0: "prompts"},
            },
            sources=(sam_decoder.__file__, __file__),
            cache_dir=cache_dir,
            threads=threads,
            int8=int8,
        )
        self.path = self.model.path

    def __call__(
        self,
        image_embeddings: torch.Tensor | np.ndarray,
        image_pe: torch.Tensor | np.ndarray,
        sparse: torch.Tensor | np.ndarray,
        dense: torch.Tensor | np.ndarray,
        multimask_output: bool,
        valid: tuple[int, int] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Same contract as :func:`decode_shared` (``dense``: the ``(1, C, h, w)`` no-mask embedding)."""
        emb = as_numpy(image_embeddings)
        vh, vw = emb.shape[2:] if valid is None else valid
        pe, prompts, no_mask, region = (
            as_numpy(image_pe),
            as_numpy(sparse),
            as_numpy(dense[:1]),
            np.empty((vh, vw), np.float32),
        )
        parts = [  # a few prompts a run (see PROMPTS_PER_RUN)
            self.model(emb, pe, prompts[start : start + PROMPTS_PER_RUN], no_mask, region)
            for start in range(0, max(len(prompts), 1), PROMPTS_PER_RUN)
        ]
        masks = parts[0][0] if len(parts) == 1 else np.concatenate([m for m, _ in parts])
        iou = parts[0][1] if len(parts) == 1 else np.concatenate([i for _, i in parts])
        sl = slice(1, None) if multimask_output else slice(0, 1)
        return torch.from_numpy(masks)[:, sl], torch.from_numpy(iou)[:, sl]

    def threads(self) -> dict[str, Any]:
        """The session's effective thread settings."""
        return self.model.threads()
