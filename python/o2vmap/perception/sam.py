"""The original segment-anything models (ViT-B/L/H) from a user checkpoint path."""

from __future__ import annotations

import threading
from pathlib import Path

import torch

from o2vmap.perception.amg import SamMaskGenerator
from o2vmap.perception.config import SamConfig
from o2vmap.perception.embedder import resolve_device

MODEL_TYPES = ("vit_b", "vit_l", "vit_h")
_MODELS: dict[tuple[str, str, str, str], torch.nn.Module] = {}
_LOCK = threading.Lock()


def build_sam(model_type: str, checkpoint: str | Path) -> torch.nn.Module:
    """Build a SAM model and load its checkpoint (segment-anything's own builder, strict load).

    Raises:
        ValueError: On an unknown ``model_type``.
        FileNotFoundError: If the checkpoint does not exist.
    """
    from segment_anything import sam_model_registry

    if model_type not in MODEL_TYPES:
        raise ValueError(f"model_type must be one of {MODEL_TYPES}, got {model_type!r}")
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"SAM checkpoint not found: {path}")
    model = sam_model_registry[model_type](checkpoint=None)
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True), strict=True)
    return model.eval()


class SamSegmenter(SamMaskGenerator):
    """Automatic masks of an original SAM model."""

    name = "sam"

    def __init__(self, config: SamConfig, reference: bool = False) -> None:
        """Load (or reuse) the model.

        Args:
            config: Checkpoint, model type, generation parameters and device.
            reference: Use segment-anything's own generator.

        Raises:
            ValueError: If no checkpoint is given.
        """
        if not config.checkpoint:
            raise ValueError("the sam segmenter needs checkpoint=PATH (no SAM weights ship with o2vmap)")
        device, dtype = resolve_device(config)
        key = (config.model_type, str(config.checkpoint), str(device), str(dtype))
        with _LOCK:
            if key not in _MODELS:
                _MODELS[key] = build_sam(config.model_type, config.checkpoint).to(device=device, dtype=dtype)
        super().__init__(_MODELS[key], config, reference=reference)
