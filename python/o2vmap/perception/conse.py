"""ConSE embedder: ImageNet classifier probabilities projected into a sentence-embedding space.

Norouzi et al., "Zero-Shot Learning by Convex Combination of Semantic Embeddings" (ICLR 2014): the embedding
of a crop is ``sum_{t in top-T} p(y_t | x) s(y_t) / sum_t p(y_t | x)``, with ``s(y)`` the all-MiniLM-L6-v2
embedding of the class sentence; text queries go through the same sentence model. The classifier is
EfficientNet-Lite0. This is *not* CLIP: it is right on ImageNet-like objects and wrong outside ImageNet; rank
queries rather than threshold cosines.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from o2vmap.perception import efficientnet_lite
from o2vmap.perception.cache import cache_dir
from o2vmap.perception.config import ConseConfig
from o2vmap.perception.efficientnet_lite import (
    INPUT_SIZE,
    EfficientNetLite0,
    load_efficientnet_lite0,
    preprocess,
)
from o2vmap.perception.embedder import (
    Embedder,
    check_masks_for,
    check_texts,
    mask_confidence,
    mask_crops,
    normalise_rows,
    resolve_device,
)
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.onnx_model import OnnxModel, onnxruntime_available
from o2vmap.perception.sentence import DIM, get_sentence_encoder
from o2vmap.perception.threads import resolve_threads, torch_threads

logger = logging.getLogger(__name__)

_CLASSIFIERS: dict[tuple[str, str, str], EfficientNetLite0] = {}
_LOCK = threading.Lock()


def imagenet_class_names() -> list[str]:
    """The 1000 ImageNet class names (from open_clip's zero-shot metadata)."""
    from open_clip.zero_shot_metadata import IMAGENET_CLASSNAMES

    return list(IMAGENET_CLASSNAMES)


def _classifier(path: str | None, device: torch.device, dtype: torch.dtype) -> EfficientNetLite0:
    key = (str(path), str(device), str(dtype))
    with _LOCK:
        if key not in _CLASSIFIERS:
            model = load_efficientnet_lite0(path).to(device=device, dtype=dtype)
            if device.type == "cpu":
                model = model.to(memory_format=torch.channels_last)
            _CLASSIFIERS[key] = model
        return _CLASSIFIERS[key]


def _onnx_classifier(
    config: ConseConfig, classifier: EfficientNetLite0, device: torch.device, dtype: torch.dtype
) -> OnnxModel | None:
    """The classifier as an onnxruntime session when ``config.backend`` asks for it (or ``auto`` allows it).

    Raises:
        ValueError: On an unknown backend, or ``onnxruntime`` off the CPU / in fp16.
    """
    backend = config.backend
    if backend not in ("auto", "torch", "onnxruntime"):
        raise ValueError(f"backend must be auto, torch or onnxruntime, got {backend!r}")
    on_cpu_fp32 = device.type == "cpu" and dtype == torch.float32
    if backend == "onnxruntime" and not on_cpu_fp32:
        raise ValueError("backend='onnxruntime' runs on the CPU in fp32 only")
    if backend == "torch" or not on_cpu_fp32 or (backend == "auto" and not onnxruntime_available()):
        return None
    threads = resolve_threads(config.threads, "threads")

    def build() -> OnnxModel:
        return OnnxModel(
            classifier,
            "efficientnet_lite0",
            (torch.zeros(2, 3, INPUT_SIZE, INPUT_SIZE),),
            ("image",),
            ("logits",),
            {"image": {0: "batch"}, "logits": {0: "batch"}},
            sources=(efficientnet_lite.__file__,),
            cache_dir=config.onnx_cache_dir,
            threads=threads,
        )

    if backend == "onnxruntime":
        return build()
    try:
        return build()
    except (OSError, RuntimeError) as exc:  # e.g. a read-only cache folder
        logger.warning("onnxruntime classifier unavailable (%s); classifying with torch", exc)
        return None


class ConseEmbedder(Embedder):
    """EfficientNet-Lite0 + all-MiniLM-L6-v2 ConSE features (384-d)."""

    name = "conse"
    dim = DIM

    def __init__(self, config: ConseConfig | None = None) -> None:
        """Load (or reuse from the process cache) the classifier and the sentence model.

        Args:
            config: Backend parameters.
        """
        self.config = config or ConseConfig()
        if self.config.crop_size != INPUT_SIZE:
            raise ValueError(f"crop_size must be {INPUT_SIZE} for EfficientNet-Lite0, got {self.config.crop_size}")
        if not 1 <= self.config.top_t <= 1000:
            raise ValueError(f"top_t must be in [1, 1000], got {self.config.top_t}")
        self.device, self.dtype = resolve_device(self.config)
        self.classifier = _classifier(self.config.classifier_weights, self.device, self.dtype)
        self._onnx = _onnx_classifier(self.config, self.classifier, self.device, self.dtype)
        self.backend = "onnxruntime" if self._onnx is not None else "torch"
        self.sentences = get_sentence_encoder(self.config.sentence_model, str(self.device))
        self.class_names = imagenet_class_names()
        self.class_embeddings = torch.from_numpy(self._class_embeddings())  # (1000, 384) on CPU

    def _class_embeddings(self) -> np.ndarray:
        """Sentence embeddings of the 1000 class sentences, kept in the o2vmap cache folder once computed."""
        sentences = [self.config.class_template.format(n) for n in self.class_names]
        weights = self.sentences.model_dir / "model.safetensors"
        h = hashlib.blake2b(digest_size=12)
        h.update(f"{weights.resolve()}:{weights.stat().st_size}:{weights.stat().st_mtime_ns}".encode())
        h.update("\n".join(sentences).encode())
        path = cache_dir("conse") / f"class_embeddings_{h.hexdigest()}.npy"
        if path.is_file():
            cached = np.load(path)
            if cached.shape == (len(sentences), DIM):
                return cached.astype(np.float32)
        emb = self.sentences.encode(sentences)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, emb)
            os.replace(tmp, path)
        except OSError as exc:  # a read-only cache is not an error
            logger.info("could not cache ConSE class embeddings at %s: %s", path, exc)
        return emb

    @torch.inference_mode()
    def class_probabilities(self, crops: np.ndarray) -> np.ndarray:
        """ImageNet softmax probabilities of uint8 ``(B, 224, 224, 3)`` crops, float32 ``(B, 1000)``."""
        out = []
        for start in range(0, len(crops), self.config.batch_size):
            x = preprocess(torch.from_numpy(crops[start : start + self.config.batch_size]))
            if self._onnx is not None:
                (logits,) = self._onnx(x.numpy())
                out.append(torch.from_numpy(logits).softmax(-1))
                continue
            x = x.to(device=self.device, dtype=self.dtype)
            if self.device.type == "cpu":
                x = x.contiguous(memory_format=torch.channels_last)
            out.append(self.classifier(x).float().softmax(-1).cpu())
        if not out:
            return np.zeros((0, 1000), dtype=np.float32)
        return torch.cat(out).numpy()

    def threads(self) -> dict[str, Any]:
        """Effective thread settings of the classifier: its onnxruntime session's, or torch's shared pool."""
        if self._onnx is not None:
            return {"torch": torch_threads(), "classifier": {"backend": "onnxruntime", **self._onnx.threads()}}
        part = {"backend": "torch", "intra_op": int(torch.get_num_threads()), "shared_with_field": True}
        return {"torch": torch_threads(), "classifier": part}

    def embed_probabilities(self, probs: np.ndarray) -> np.ndarray:
        """ConSE combination of the top-T classes, unit-norm float32 ``(B, 384)``."""
        probs_t = torch.from_numpy(np.asarray(probs, dtype=np.float32))
        top_p, top_i = probs_t.topk(self.config.top_t, dim=-1)
        emb = (top_p[..., None] * self.class_embeddings[top_i]).sum(1) / top_p.sum(-1, keepdim=True).clamp(min=1e-12)
        return normalise_rows(emb.numpy())

    def encode_masks(self, rgb: np.ndarray, mask_set: MaskSet) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Embedder.encode_masks`; confidence is the mask score clipped to [0, 1]."""
        rgb, mask_set = check_masks_for(rgb, mask_set)
        if len(mask_set) == 0:
            return np.zeros((0, self.dim), dtype=np.float32), np.zeros(0, dtype=np.float32)
        crops = mask_crops(rgb, mask_set, self.config)
        return self.embed_probabilities(self.class_probabilities(crops)), mask_confidence(mask_set)

    def encode_text(self, texts: Sequence[str]) -> np.ndarray:
        """See :meth:`Embedder.encode_text`."""
        return self.sentences.encode(check_texts(texts))
