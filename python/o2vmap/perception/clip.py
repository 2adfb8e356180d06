"""open_clip embedder: object-level CLIP features of mask crops and CLIP text features.

Weights come from a local checkpoint file or an open_clip pretrained tag that is already in a local cache
(Hugging Face hub cache or open_clip's URL cache); by default nothing is downloaded, and missing weights fail at
once with a message naming the folders searched and the opt-in switch. ``download=True``
(``--set perception.embedders.clip.download=true``) lets open_clip fetch the tag when it is not cached.
``allow_random_weights=True`` builds the architecture with random weights, for tests of shapes, batching and
devices only: such features mean nothing.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from o2vmap.perception.config import ClipConfig
from o2vmap.perception.embedder import (
    Embedder,
    check_masks_for,
    check_texts,
    mask_confidence,
    mask_crops,
    resolve_device,
)
from o2vmap.perception.masks import MaskSet

logger = logging.getLogger(__name__)

HF_WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
_MODELS: dict[tuple[str, str, str, str], tuple[torch.nn.Module, object]] = {}
_LOCK = threading.Lock()


def _cache_dirs(cache_dir: str | None) -> list[Path]:
    dirs = [Path(cache_dir)] if cache_dir else []
    home = Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface"))
    dirs += [Path(os.environ.get("HF_HUB_CACHE", home / "hub")), Path.home() / ".cache" / "clip"]
    return dirs


def _cached_tag_file(model_name: str, tag: str, cache_dir: str | None) -> Path | None:
    """A local file holding the weights of an open_clip pretrained tag, or None; never touches the network."""
    import open_clip

    cfg = open_clip.get_pretrained_cfg(model_name, tag)
    if not cfg:
        return None
    dirs = _cache_dirs(cache_dir)
    hub = cfg.get("hf_hub", "")
    if hub:
        repo_id, filename = os.path.split(hub)  # "org/name/" or "org/name/file.bin", as open_clip splits it
        from huggingface_hub import try_to_load_from_cache

        for folder in dirs:
            for name in [filename] if filename else HF_WEIGHT_FILES:
                found = try_to_load_from_cache(repo_id, name, cache_dir=str(folder))
                if isinstance(found, str) and os.path.isfile(found):
                    return Path(found)
    url = cfg.get("url", "")
    if url:
        for folder in dirs:
            candidate = folder / os.path.basename(url)
            if candidate.is_file():
                return candidate
    return None


def find_local_clip_weights(config: ClipConfig) -> Path | None:
    """Where local CLIP weights for ``config`` are, or None.

    With ``pretrained`` set: that file, or the cached file of that tag. Without: the cached file of any known
    tag of ``config.model_name``.
    """
    import open_clip

    if config.pretrained:
        path = Path(config.pretrained)
        if path.is_file():
            return path
        return _cached_tag_file(config.model_name, config.pretrained, config.cache_dir)
    for tag in open_clip.list_pretrained_tags_by_model(config.model_name):
        found = _cached_tag_file(config.model_name, tag, config.cache_dir)
        if found is not None:
            return found
    return None


DOWNLOAD_SWITCH = "--set perception.embedders.clip.download=true"
"""The command-line switch that lets the CLIP backend fetch its pretrained tag."""


def download_tag(config: ClipConfig) -> str:
    """The open_clip pretrained tag that ``download=True`` fetches: ``pretrained``, else the model's first tag.

    Raises:
        ValueError: ``pretrained`` names a file (nothing to download), or the model has no pretrained tag.
    """
    import open_clip

    if config.pretrained:
        if Path(config.pretrained).suffix or os.sep in config.pretrained:
            raise ValueError(f"pretrained: {config.pretrained!r} is a file path, not an open_clip tag to download")
        return config.pretrained
    tags = open_clip.list_pretrained_tags_by_model(config.model_name)
    if not tags:
        raise ValueError(f"model_name: open_clip knows no pretrained tag of {config.model_name!r}")
    return str(tags[0])


def searched_places(config: ClipConfig) -> list[str]:
    """The files and folders :func:`find_local_clip_weights` looks in, for error messages."""
    places = [config.pretrained] if config.pretrained and Path(config.pretrained).suffix else []
    return places + [str(folder) for folder in _cache_dirs(config.cache_dir)]


def require_clip_weights(config: ClipConfig) -> None:
    """Fail at once when the CLIP backend would find no weights (before any slow work).

    Raises:
        FileNotFoundError: No local weights, no random weights allowed and ``download`` off; the message names the
            download switch and the places searched.
    """
    if config.allow_random_weights and config.pretrained is None:
        return
    if config.download or find_local_clip_weights(config) is not None:
        return
    wanted = config.pretrained or f"any pretrained tag of {config.model_name}"
    raise FileNotFoundError(
        f"no local CLIP weights for {config.model_name} ({wanted}); looked in: {', '.join(searched_places(config))}. "
        f"Nothing is downloaded unless you opt in: {DOWNLOAD_SWITCH} (fetches open_clip's "
        f"{_tag_for_message(config)!r} weights, needs the network), or --set "
        "perception.embedders.clip.pretrained=PATH to a checkpoint file"
    )


def _tag_for_message(config: ClipConfig) -> str:
    try:
        return download_tag(config)
    except ValueError:
        return str(config.pretrained)


def _resolve_weights(config: ClipConfig) -> tuple[str | None, bool, str]:
    """(checkpoint file, open_clip tag to download, or None for random; force_quick_gelu; description)."""
    import open_clip

    if config.pretrained is None and config.allow_random_weights:
        return None, False, "random weights (plumbing only, features are meaningless)"
    found = find_local_clip_weights(config)
    if found is None:
        require_clip_weights(config)  # raises unless download is on
        tag = download_tag(config)
        quick_gelu = bool(open_clip.get_pretrained_cfg(config.model_name, tag).get("quick_gelu", False))
        return tag, quick_gelu, f"open_clip tag {tag!r}, downloaded (download=true)"
    quick_gelu = False
    tag = config.pretrained if config.pretrained and not Path(config.pretrained).is_file() else None
    if tag is None:  # a file: take quick-gelu from the tag it was found for, if any
        for known in open_clip.list_pretrained_tags_by_model(config.model_name):
            if _cached_tag_file(config.model_name, known, config.cache_dir) == found:
                tag = known
                break
    if tag:
        quick_gelu = bool(open_clip.get_pretrained_cfg(config.model_name, tag).get("quick_gelu", False))
    return str(found), quick_gelu, f"checkpoint {found}"


def _create_model(config: ClipConfig, checkpoint: str | None, quick_gelu: bool) -> torch.nn.Module:
    """The open_clip model from a checkpoint file, a tag to download (``download=True``) or random weights.

    Raises:
        RuntimeError: The download failed (the message says where the weights were to go and why).
    """
    import open_clip

    downloading = checkpoint is not None and not Path(checkpoint).is_file()
    try:
        return open_clip.create_model(
            config.model_name,
            pretrained=checkpoint,
            force_quick_gelu=quick_gelu,
            device="cpu",
            cache_dir=config.cache_dir if downloading else None,
        )
    except (OSError, RuntimeError, ValueError) as error:
        if not downloading:
            raise
        raise RuntimeError(
            f"could not download the open_clip weights {config.model_name} / {checkpoint!r} "
            f"(into {config.cache_dir or 'the default cache'}): {error}"
        ) from error


class ClipEmbedder(Embedder):
    """open_clip image/text features (512-d for ViT-B-16).

    Attributes:
        weights: Where the weights came from (a file, or "random weights ...").
        random_weights: True when built with random weights.
    """

    name = "clip"

    def __init__(self, config: ClipConfig | None = None) -> None:
        """Build (or reuse from the process cache) the model.

        Args:
            config: Model name, weights, crop and device parameters.

        Raises:
            FileNotFoundError: If no local weights are found, random weights are not allowed and ``download`` is
                off (the message names the switch and the places searched).
            RuntimeError: ``download`` is on and the download failed.
        """
        import open_clip

        self.config = config or ClipConfig()
        self.device, self.dtype = resolve_device(self.config)
        checkpoint, quick_gelu, self.weights = _resolve_weights(self.config)
        self.random_weights = checkpoint is None
        key = (self.config.model_name, str(checkpoint), str(self.device), str(self.dtype))
        with _LOCK:
            if key not in _MODELS:
                model = _create_model(self.config, checkpoint, quick_gelu)
                model = model.eval().to(device=self.device, dtype=self.dtype)
                _MODELS[key] = (model, open_clip.get_tokenizer(self.config.model_name))
        self.model, self.tokenizer = _MODELS[key]
        if self.random_weights:
            logger.warning("CLIP %s built with random weights: for plumbing tests only", self.config.model_name)
        visual = self.model.visual
        self.dim = int(visual.output_dim)
        size = visual.image_size
        self.image_size = int(size[0] if isinstance(size, (tuple, list)) else size)
        mean = getattr(visual, "image_mean", None) or open_clip.OPENAI_DATASET_MEAN
        std = getattr(visual, "image_std", None) or open_clip.OPENAI_DATASET_STD
        self._mean = torch.tensor(mean, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(std, device=self.device).view(1, 3, 1, 1)

    @torch.inference_mode()
    def encode_crops(self, crops: np.ndarray) -> np.ndarray:
        """Unit-norm float32 ``(B, D)`` features of uint8 ``(B, S, S, 3)`` crops, ``batch_size`` at a time."""
        out = []
        for start in range(0, len(crops), self.config.batch_size):
            x = torch.from_numpy(crops[start : start + self.config.batch_size]).to(self.device)
            x = x.permute(0, 3, 1, 2).float().div_(255.0)
            if x.shape[-1] != self.image_size:
                x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False)
            x = ((x - self._mean) / self._std).to(self.dtype)
            out.append(F.normalize(self.model.encode_image(x).float(), dim=-1).cpu())
        if not out:
            return np.zeros((0, self.dim), dtype=np.float32)
        return torch.cat(out).numpy().astype(np.float32)

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Embedder.encode_masks`; confidence is the mask score clipped to [0, 1]."""
        rgb, mask_set = check_masks_for(rgb, mask_set)
        if len(mask_set) == 0:
            return np.zeros((0, self.dim), dtype=np.float32), np.zeros(0, dtype=np.float32)
        crops = mask_crops(rgb, mask_set, self.config)
        return self.encode_crops(crops), mask_confidence(mask_set)

    @torch.inference_mode()
    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """See :meth:`Embedder.encode_text`."""
        texts = check_texts(texts)
        if not texts:
            return np.zeros((0, self.dim), dtype=np.float32)
        out = []
        for start in range(0, len(texts), self.config.batch_size):
            tokens = self.tokenizer(texts[start : start + self.config.batch_size]).to(self.device)
            out.append(F.normalize(self.model.encode_text(tokens).float(), dim=-1).cpu())
        return torch.cat(out).numpy().astype(np.float32)
