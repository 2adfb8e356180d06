"""Image encoders run with onnxruntime: the torch encoder exported once per machine, height and width dynamic.

For MobileSAM's TinyViT the onnxruntime graph is about 20% faster than torch on one CPU thread (batch norms
folded into the convolutions, fused kernels) and equal to it up to float rounding; its int8 variant quantises
the MatMul weights of the attention and MLP layers. The graph is traced at a non-square size at which every
windowed stage pads (so the padding is traced as computed from the input, not as constants) and checked by
the tests at sizes with and without padding.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from o2vmap.perception import tiny_vit
from o2vmap.perception.onnx_model import OnnxModel, as_numpy

EXPORT_SIZE = (1024, 768)
"""``(H, W)`` traced for the export: every TinyViT window stage pads at this size."""


class OnnxImageEncoder:
    """A TinyViT image encoder as an onnxruntime session: ``(1, 3, H, W)`` -> ``(1, C, ceil(H/16), ceil(W/16))``."""

    def __init__(self, encoder: nn.Module, cache_dir: str | None = None, threads: int = 1, int8: bool = False) -> None:
        """Export (once per machine) and open the session.

        Args:
            encoder: The fp32 CPU :class:`~o2vmap.perception.tiny_vit.TinyViT`.
            cache_dir: Where exported graphs are kept; None means the default cache folder.
            threads: onnxruntime intra-op threads.
            int8: Run the dynamically int8-quantised graph.
        """
        h, w = EXPORT_SIZE
        self.model = OnnxModel(
            encoder,
            "tinyvit_encoder",
            (torch.zeros(1, 3, h, w),),
            ("image",),
            ("embeddings",),
            {"image": {2: "height", 3: "width"}, "embeddings": {2: "grid_h", 3: "grid_w"}},
            sources=(tiny_vit.__file__, __file__),
            cache_dir=cache_dir,
            threads=threads,
            int8=int8,
        )
        self.path = self.model.path

    def __call__(self, x: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Embeddings of a normalised ``(1, 3, H, W)`` image."""
        (out,) = self.model(as_numpy(x))
        return torch.from_numpy(out)

    def threads(self) -> dict[str, Any]:
        """The session's effective thread settings."""
        return self.model.threads()
