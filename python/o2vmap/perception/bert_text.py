"""A BERT sentence encoder in numpy: the all-MiniLM-L6-v2 recipe without torch or transformers.

Text queries of a loaded run need only the sentence model, and importing torch and transformers costs seconds
before the first answer. This module reads the same ``tokenizer.json`` (with the ``tokenizers`` package, the
tokenizer transformers' fast BERT tokenizer runs) and the same ``model.safetensors`` weights (with
``safetensors.numpy``), and runs the BERT encoder forward in numpy: embeddings + LayerNorm, ``num_hidden_layers``
blocks of multi-head self-attention and a GELU feed-forward, each followed by a residual LayerNorm; then the
sentence-transformers pooling (mean over the attention mask) and L2 normalisation. The embeddings agree with
transformers' ``AutoModel`` path (:class:`o2vmap.perception.sentence.SentenceEncoder` with
``backend="transformers"``) to float32 rounding (``tests/test_perception_text_light.py`` checks 1e-6).

GELU is the exact one (``0.5 x (1 + erf(x / sqrt 2))``, BERT's ``"gelu"``): numpy has no erf, so :func:`erf` is
the rational approximation of Eigen's and XLA's float32 ``erf``, evaluated in float64 (error below 1e-7, under
float32 rounding at 1).
The forward runs numpy's BLAS on one thread (``threadpoolctl``, when installed): the matrices of a few queries are
small, and BLAS threads spinning on a shared 2-core machine made one query up to 30x slower.
Only the architecture of BERT checkpoints is supported (``model_type`` ``"bert"``, absolute position embeddings,
``hidden_act`` ``"gelu"``); :func:`supports` says whether a model folder is one.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

MAX_LENGTH = 128
"""Tokens per text at most (longer texts are truncated), as the transformers path asks its tokenizer."""

_ERF_LIMIT = 4.0  # the rational form below is fitted on [-4, 4]; erf(4) = 1 - 1.5e-8
_ERF_NUMERATOR = (
    -2.72614225801306e-10,
    2.77068142495902e-08,
    -2.10102402082508e-06,
    -5.69250639462346e-05,
    -7.34990630326855e-04,
    -2.95459980854025e-03,
    -1.60960333262415e-02,
)
"""Coefficients of ``x^12 ... x^0`` in ``x^2`` of the odd numerator (Eigen's and XLA's float32 ``erf``)."""
_ERF_DENOMINATOR = (
    -1.45660718464996e-05,
    -2.13374055278905e-04,
    -1.68282697438203e-03,
    -7.37332916720468e-03,
    -1.42647390514189e-02,
)
"""Coefficients of ``x^8 ... x^0`` in ``x^2`` of the even denominator."""


def erf(x: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The error function, elementwise, in float64 (absolute error below 1e-7, under a float32 ulp at 1).

    The rational form ``x P(x^2) / Q(x^2)`` on ``x`` clipped to ``[-4, 4]`` of Eigen's and XLA's float32 ``erf``,
    evaluated in float64: its largest error against :func:`math.erf` on a 1e-5 grid over ``[-8, 8]`` is 6.5e-8
    (``tests/test_perception_text_light.py`` checks 1e-7). A dozen array operations, no table lookup: a sixth of
    the time of the cubic table interpolation it replaced, which made GELU a third of a text query.

    Args:
        x: Values (any shape).

    Returns:
        ``erf(x)``, float64, same shape.
    """
    v = np.clip(np.asarray(x, np.float64), -_ERF_LIMIT, _ERF_LIMIT)
    v2 = v * v
    p = np.full_like(v2, _ERF_NUMERATOR[0])
    for c in _ERF_NUMERATOR[1:]:
        p *= v2
        p += c
    q = np.full_like(v2, _ERF_DENOMINATOR[0])
    for c in _ERF_DENOMINATOR[1:]:
        q *= v2
        q += c
    return np.clip(v * p / q, -1.0, 1.0)  # the fit overshoots 1 by 1e-8 near the ends


def gelu(x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """Exact GELU ``0.5 x (1 + erf(x / sqrt 2))`` (BERT's ``hidden_act = "gelu"``), float32 in and out.

    Absolute error below ``max(|x|, 1) x 1.2e-7`` (that of :func:`erf`, halved and times ``|x|``, plus the float32
    rounding of the result): what float32 arithmetic of the same formula (torch's ``gelu`` on the CPU) makes too.
    """
    x64 = x.astype(np.float64)
    return (0.5 * x64 * (1.0 + erf(x64 / math.sqrt(2.0)))).astype(np.float32)


def supports(model_dir: str | Path) -> bool:
    """Whether a model folder holds a BERT checkpoint this encoder runs (config, tokenizer and safetensors weights)."""
    folder = Path(model_dir)
    try:
        config = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return (
        isinstance(config, dict)
        and config.get("model_type") == "bert"
        and config.get("hidden_act", "gelu") == "gelu"
        and config.get("position_embedding_type", "absolute") == "absolute"
        and (folder / "tokenizer.json").is_file()
        and (folder / "model.safetensors").is_file()
    )


def _blas_controller() -> Any:
    """A ``threadpoolctl.ThreadpoolController`` (None when threadpoolctl is not installed)."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController()


def _layer_norm(x: npt.NDArray[np.float32], weight: np.ndarray, bias: np.ndarray, eps: float) -> np.ndarray:
    mean = x.mean(-1, keepdims=True)
    centered = x - mean
    var = (centered * centered).mean(-1, keepdims=True)
    return (centered / np.sqrt(var + np.float32(eps)) * weight + bias).astype(np.float32)


class BertTextEncoder:
    """Mean-pooled, L2-normalised sentence embeddings of a BERT checkpoint, computed in numpy.

    Attributes:
        model_dir: The model folder.
        dim: Embedding size (the model's ``hidden_size``).

    Example:
        >>> enc = BertTextEncoder(packaged_model_dir())  # doctest: +SKIP
        >>> enc.encode(["a photo of a mug"]).shape  # doctest: +SKIP
        (1, 384)
    """

    def __init__(self, model_dir: str | Path) -> None:
        """Load the tokenizer and the weights.

        Args:
            model_dir: Folder with ``config.json``, ``tokenizer.json`` and ``model.safetensors``.

        Raises:
            FileNotFoundError: A file is missing.
            ValueError: The folder holds no BERT checkpoint this encoder runs, or the weights miss a tensor (named).
        """
        from safetensors.numpy import load_file
        from tokenizers import Tokenizer

        self.model_dir = Path(model_dir)
        for name in ("config.json", "tokenizer.json", "model.safetensors"):
            if not (self.model_dir / name).is_file():
                raise FileNotFoundError(f"sentence model: {self.model_dir / name} not found")
        if not supports(self.model_dir):
            raise ValueError(
                f"sentence model: {self.model_dir} is not a BERT checkpoint with gelu and absolute positions"
            )
        config = json.loads((self.model_dir / "config.json").read_text(encoding="utf-8"))
        self.dim = int(config["hidden_size"])
        self.heads = int(config["num_attention_heads"])
        self.layers = int(config["num_hidden_layers"])
        self.eps = float(config.get("layer_norm_eps", 1e-12))
        self.max_positions = int(config.get("max_position_embeddings", 512))
        tokenizer = Tokenizer.from_file(str(self.model_dir / "tokenizer.json"))
        tokenizer.no_padding()  # padded per batch to its longest text below, as the transformers path pads
        tokenizer.enable_truncation(max_length=min(MAX_LENGTH, self.max_positions))
        self.tokenizer = tokenizer
        weights = load_file(str(self.model_dir / "model.safetensors"))
        prefix = "bert." if "bert.embeddings.word_embeddings.weight" in weights else ""

        def get(name: str) -> np.ndarray:
            key = prefix + name
            if key not in weights:
                raise ValueError(f"sentence model: {self.model_dir / 'model.safetensors'} has no tensor {key!r}")
            return np.ascontiguousarray(weights[key], dtype=np.float32)

        self._word = get("embeddings.word_embeddings.weight")
        self._position = get("embeddings.position_embeddings.weight")
        self._token_type = get("embeddings.token_type_embeddings.weight")
        self._embed_norm = (get("embeddings.LayerNorm.weight"), get("embeddings.LayerNorm.bias"))
        self._blocks: list[dict[str, Any]] = []
        for k in range(self.layers):
            p = f"encoder.layer.{k}."
            q, kk, v = (get(p + f"attention.self.{n}.weight") for n in ("query", "key", "value"))
            self._blocks.append(
                {
                    # one (D, 3D) matrix for q, k and v: x @ W.T of each, side by side
                    "qkv_w": np.ascontiguousarray(np.concatenate([q, kk, v], axis=0).T),
                    "qkv_b": np.concatenate([get(p + f"attention.self.{n}.bias") for n in ("query", "key", "value")]),
                    "out_w": np.ascontiguousarray(get(p + "attention.output.dense.weight").T),
                    "out_b": get(p + "attention.output.dense.bias"),
                    "norm1": (get(p + "attention.output.LayerNorm.weight"), get(p + "attention.output.LayerNorm.bias")),
                    "up_w": np.ascontiguousarray(get(p + "intermediate.dense.weight").T),
                    "up_b": get(p + "intermediate.dense.bias"),
                    "down_w": np.ascontiguousarray(get(p + "output.dense.weight").T),
                    "down_b": get(p + "output.dense.bias"),
                    "norm2": (get(p + "output.LayerNorm.weight"), get(p + "output.LayerNorm.bias")),
                }
            )
        self._threads = _blas_controller()
        if self.dim % self.heads:
            raise ValueError(f"sentence model: hidden_size {self.dim} is not a multiple of {self.heads} heads")

    def tokenize(self, texts: Sequence[str]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Token ids and attention mask ``(T, L)``, padded with id 0 to the longest text (``[CLS] ... [SEP]``)."""
        encodings = self.tokenizer.encode_batch(list(texts))
        length = max((len(e.ids) for e in encodings), default=0)
        ids = np.zeros((len(encodings), length), np.int64)
        mask = np.zeros((len(encodings), length), np.int64)
        for row, e in enumerate(encodings):  # per text, not per token
            ids[row, : len(e.ids)] = e.ids
            mask[row, : len(e.ids)] = 1
        return ids, mask

    def hidden_states(self, ids: npt.NDArray[np.int64], mask: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The last hidden state ``(T, L, D)`` float32 of token ids and attention mask ``(T, L)``."""
        with self._one_blas_thread():
            return self._forward(ids, mask)

    @contextlib.contextmanager
    def _one_blas_thread(self) -> Iterator[None]:
        if self._threads is None:
            yield
            return
        with self._threads.limit(limits=1, user_api="blas"):
            yield

    def _embed(
        self, ids: npt.NDArray[np.int64], mask: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The normalised input embeddings ``(T L, D)`` and the attention bias ``(T, 1, 1, L)``."""
        t, length = ids.shape
        x = self._word[ids] + self._position[:length][None] + self._token_type[0]
        x = _layer_norm(x.astype(np.float32), *self._embed_norm, self.eps)
        # masked keys get the most negative float: their softmax weight is exactly 0, as in transformers
        bias = np.where(mask[:, None, None, :] > 0, np.float32(0), np.finfo(np.float32).min).astype(np.float32)
        return x.reshape(t * length, self.dim), bias

    def _forward(self, ids: npt.NDArray[np.int64], mask: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        t, length = ids.shape
        heads, width = self.heads, self.dim // self.heads
        scale = np.float32(1.0 / math.sqrt(width))
        x, bias = self._embed(ids, mask)  # dense layers on (T L, D) rows: one BLAS call each
        for block in self._blocks:
            qkv = x @ block["qkv_w"] + block["qkv_b"]  # (T L, 3D)
            qkv = qkv.reshape(t, length, 3, heads, width).transpose(2, 0, 3, 1, 4)  # (3, T, H, L, w)
            q, k, v = qkv[0], qkv[1], qkv[2]
            scores = (q @ k.transpose(0, 1, 3, 2)) * scale + bias  # (T, H, L, L)
            scores = scores - scores.max(-1, keepdims=True)
            weights = np.exp(scores)
            weights /= weights.sum(-1, keepdims=True)
            context = (weights @ v).transpose(0, 2, 1, 3).reshape(t * length, self.dim)
            x = _layer_norm(context @ block["out_w"] + block["out_b"] + x, *block["norm1"], self.eps)
            h = gelu((x @ block["up_w"] + block["up_b"]).astype(np.float32))
            x = _layer_norm(h @ block["down_w"] + block["down_b"] + x, *block["norm2"], self.eps)
        x = x.reshape(t, length, self.dim)
        return x

    def encode(self, texts: Sequence[str], batch_size: int = 64) -> npt.NDArray[np.float32]:
        """Unit-norm float32 ``(T, D)`` sentence embeddings (mean over each text's tokens, then L2-normalised).

        Args:
            texts: The texts.
            batch_size: Texts per forward (padded to the longest of the batch).
        """
        texts = list(texts)
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        out = np.zeros((len(texts), self.dim), np.float32)
        for start in range(0, len(texts), batch_size):
            ids, mask = self.tokenize(texts[start : start + batch_size])
            hidden = self.hidden_states(ids, mask)
            weight = mask[..., None].astype(np.float32)
            pooled = (hidden * weight).sum(1) / np.maximum(weight.sum(1), np.float32(1e-9))
            norm = np.linalg.norm(pooled, axis=-1, keepdims=True)
            out[start : start + len(ids)] = pooled / np.maximum(norm, np.float32(1e-12))
        return out
