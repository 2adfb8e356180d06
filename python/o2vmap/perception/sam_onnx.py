"""The shared-image SAM mask decoder exported to ONNX and run with onnxruntime (faster than torch on CPU).

The export (of :func:`o2vmap.perception.sam_decoder.decode_shared`, all 4 mask outputs, dynamic prompt count)
is done once per machine and kept in a cache folder (``$O2VMAP_CACHE`` or ``~/.cache/o2vmap``), keyed by a
digest of the decoder's weights and the torch version; sessions are cached per process.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import threading
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from o2vmap.perception.cache import cache_dir
from o2vmap.perception.sam_decoder import decode_shared

logger = logging.getLogger(__name__)

_SESSIONS: dict[tuple[str, int], object] = {}
_LOCK = threading.Lock()


PROMPTS_PER_RUN = 16
"""Prompts decoded per onnxruntime run: 16 need about 0.5 GB at their peak, 64 about 2 GB, at the same speed."""


def onnxruntime_available() -> bool:
    """True when onnxruntime can be imported."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def default_cache_dir() -> Path:
    """``$O2VMAP_CACHE`` or ``~/.cache/o2vmap``, with an ``onnx`` subfolder."""
    return cache_dir("onnx")


class _SharedDecoder(nn.Module):
    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, emb: torch.Tensor, pe: torch.Tensor, sparse: torch.Tensor, dense: torch.Tensor):
        return decode_shared(self.decoder, emb, pe, sparse, dense, None)


def _digest(decoder: nn.Module) -> str:
    h = hashlib.blake2b(digest_size=12)
    h.update(torch.__version__.encode())
    for name, tensor in decoder.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()


def export_decoder(decoder: nn.Module, path: Path, tokens: int = 2) -> None:
    """Export the shared-image decoder to ``path`` (atomic: written to a temporary file, then renamed)."""
    c = decoder.transformer_dim
    emb = torch.zeros(1, c, 64, 64)
    sparse = torch.zeros(4, tokens, c)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=path.parent)
    os.close(fd)
    try:
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about shape constants (fixed here: 64x64, C)
            torch.onnx.export(
                _SharedDecoder(decoder).eval(),
                (emb, emb.clone(), sparse, emb.clone()),
                tmp,
                dynamo=False,
                opset_version=17,
                input_names=["image_embeddings", "image_pe", "sparse", "dense"],
                output_names=["masks", "iou"],
                dynamic_axes={"sparse": {0: "prompts"}, "masks": {0: "prompts"}, "iou": {0: "prompts"}},
            )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


class OnnxSharedDecoder:
    """onnxruntime session of the shared-image decoder of one SAM model (CPU, fp32)."""

    def __init__(self, decoder: nn.Module, cache_dir: str | Path | None = None, threads: int | None = None) -> None:
        """Export (once per machine) and open the session.

        Args:
            decoder: The model's ``MaskDecoder`` (fp32).
            cache_dir: Where exported graphs are kept; None means :func:`default_cache_dir`.
            threads: onnxruntime intra-op threads; None means ``torch.get_num_threads()``.
        """
        import onnxruntime as ort

        folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.path = folder / f"sam_shared_decoder_{_digest(decoder)}.onnx"
        threads = threads or torch.get_num_threads()
        key = (str(self.path), threads)
        with _LOCK:
            if key not in _SESSIONS:
                if not self.path.is_file():
                    logger.info("exporting the SAM decoder to %s (once per machine)", self.path)
                    export_decoder(decoder, self.path)
                options = ort.SessionOptions()
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
                _SESSIONS[key] = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        self.session = _SESSIONS[key]

    def __call__(
        self,
        image_embeddings: torch.Tensor,
        image_pe: torch.Tensor,
        sparse: torch.Tensor,
        dense: torch.Tensor,
        multimask_output: bool,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Same contract as :func:`decode_shared`."""
        shared = {"image_embeddings": _np(image_embeddings), "image_pe": _np(image_pe), "dense": _np(dense[:1])}
        prompts = _np(sparse)
        parts = [  # a few prompts a run: the decoder's working memory grows with them (64 at once: +2 GB)
            self.session.run(None, {**shared, "sparse": prompts[start : start + PROMPTS_PER_RUN]}, _shrink_arena())
            for start in range(0, max(len(prompts), 1), PROMPTS_PER_RUN)
        ]
        masks = np.concatenate([m for m, _ in parts]) if len(parts) > 1 else parts[0][0]
        iou = np.concatenate([i for _, i in parts]) if len(parts) > 1 else parts[0][1]
        sl = slice(1, None) if multimask_output else slice(0, 1)
        return torch.from_numpy(masks[:, sl]), torch.from_numpy(iou[:, sl])


def _shrink_arena() -> object:
    """Run options that give the CPU arena's growth back after the run (else a decode's peak stays resident)."""
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().float().cpu().numpy())
