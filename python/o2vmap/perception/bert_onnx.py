"""The BERT encoder of :mod:`o2vmap.perception.bert_text` as an ONNX graph run by onnxruntime (no torch).

A warm text query is one BERT forward over a handful of tokens: the matrix products read all the weights (about
90 MB in float32 for all-MiniLM-L6-v2), and numpy's BLAS packs each weight matrix again at every call; onnxruntime
packs them once when the session is built. Measured here on one core for phrases of 7-8 tokens: 6.5 ms a phrase
against the numpy forward's 11.3 ms. The graph is built in memory from the weights
:class:`~o2vmap.perception.bert_text.BertTextEncoder` already loaded (:mod:`o2vmap.perception.onnx_proto`: no
export, no torch, no ``onnx`` import, no file): the six blocks of attention and feed-forward with onnxruntime's
``LayerNormalization``, ``Softmax`` and ``Erf``; the embeddings, their LayerNorm, the attention mask bias and the
pooling stay in numpy. Its embeddings agree with the numpy forward's and transformers' to float32 rounding
(``tests/test_perception_text_light.py`` checks 1e-6 on the embeddings and 1e-4 on the hidden states, whose
values reach about 10), and a text's embedding does not depend on the batch it is encoded in (bit for bit,
measured; the numpy forward's differs by about 1e-7 with the batch).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from o2vmap.perception.bert_text import BertTextEncoder
from o2vmap.perception.onnx_proto import GraphWriter

OPSET = 17
"""ONNX opset of the graph (17: ``LayerNormalization``)."""


def model_bytes(enc: BertTextEncoder) -> bytes:
    """The ONNX model of ``enc``'s transformer blocks: ``x (B, L, D)`` and ``bias (B, 1, 1, L)`` -> ``hidden``."""
    g = GraphWriter()
    width = enc.dim // enc.heads
    heads_shape = g.const("heads_shape", np.array([0, 0, enc.heads, width], np.int64))
    model_shape = g.const("model_shape", np.array([0, 0, enc.dim], np.int64))
    split = g.const("split", np.array([enc.dim] * 3, np.int64))
    scale = g.const("scale", np.array(1.0 / math.sqrt(width), np.float32))
    half = g.const("half", np.array(0.5, np.float32))
    one = g.const("one", np.array(1.0, np.float32))
    inv_sqrt2 = g.const("inv_sqrt2", np.array(1.0 / math.sqrt(2.0), np.float32))

    def dense(x: str, b: dict[str, Any], key: str, p: str) -> str:
        product = g.node("MatMul", [x, g.const(f"{p}{key}_w", b[f"{key}_w"])], f"{p}{key}_mm")
        return g.node("Add", [product, g.const(f"{p}{key}_b", b[f"{key}_b"])], f"{p}{key}")

    def norm(x: str, weights: tuple[np.ndarray, np.ndarray], name: str) -> str:
        w, b = g.const(name + "_w", weights[0]), g.const(name + "_b", weights[1])
        return g.node("LayerNormalization", [x, w, b], name, axis=-1, epsilon=float(enc.eps))

    def heads(x: str, perm: list[int], name: str) -> str:
        return g.node("Transpose", [g.node("Reshape", [x, heads_shape], name + "4")], name, perm=perm)

    x = "x"
    for k, b in enumerate(enc._blocks):
        p = f"l{k}_"
        g.node("Split", [dense(x, b, "qkv", p), split], [p + "q", p + "k", p + "v"], axis=-1)
        q, kt, v = (
            heads(p + "q", [0, 2, 1, 3], p + "qt"),
            heads(p + "k", [0, 2, 3, 1], p + "kt"),
            heads(p + "v", [0, 2, 1, 3], p + "vt"),
        )
        scores = g.node("Mul", [g.node("MatMul", [q, kt], p + "qk"), scale], p + "scaled")
        weights = g.node("Softmax", [g.node("Add", [scores, "bias"], p + "scores")], p + "attn", axis=-1)
        context = g.node("Transpose", [g.node("MatMul", [weights, v], p + "ctx4")], p + "ctxt", perm=[0, 2, 1, 3])
        context = g.node("Reshape", [context, model_shape], p + "ctx")
        a = norm(g.node("Add", [dense(context, b, "out", p), x], p + "res1"), b["norm1"], p + "a")
        up = dense(a, b, "up", p)
        erf = g.node("Erf", [g.node("Mul", [up, inv_sqrt2], p + "up_s")], p + "erf")
        gelu = g.node("Mul", [g.node("Mul", [up, half], p + "up_h"), g.node("Add", [erf, one], p + "erf1")], p + "gelu")
        x = norm(g.node("Add", [dense(gelu, b, "down", p), a], p + "res2"), b["norm2"], p + "x")
    g.node("Identity", [x], "hidden")
    shape: list[int | str] = ["batch", "length", enc.dim]
    return g.model(
        "bert_blocks",
        [("x", np.float32, shape), ("bias", np.float32, ["batch", 1, 1, "length"])],
        [("hidden", np.float32, shape)],
        opset=OPSET,
    )


class OnnxBertTextEncoder(BertTextEncoder):
    """:class:`~o2vmap.perception.bert_text.BertTextEncoder` with its transformer blocks run by onnxruntime.

    Same tokenizer, weights, embeddings, pooling and normalisation; only :meth:`hidden_states` differs (one
    onnxruntime session, one intra-op thread, no spinning: the matrices of a query are small).

    Example:
        >>> enc = OnnxBertTextEncoder(packaged_model_dir())  # doctest: +SKIP
        >>> enc.encode(["a photo of a mug"]).shape  # doctest: +SKIP
        (1, 384)
    """

    def __init__(self, model_dir: str | Path, threads: int = 1) -> None:
        """Load the tokenizer and weights and build the session.

        Args:
            model_dir: Folder with ``config.json``, ``tokenizer.json`` and ``model.safetensors``.
            threads: onnxruntime intra-op threads (>= 1).

        Raises:
            FileNotFoundError: A file is missing.
            ValueError: Not a BERT checkpoint this encoder runs, a missing tensor, or ``threads`` < 1.
        """
        if int(threads) < 1:
            raise ValueError(f"threads: expected >= 1, got {threads}")
        super().__init__(model_dir)
        import onnxruntime as ort

        from o2vmap.perception.threads import session_options

        self._session = ort.InferenceSession(
            model_bytes(self), session_options(int(threads)), providers=["CPUExecutionProvider"]
        )
        self._blocks = []  # the session holds the weights now

    def threads(self) -> dict[str, Any]:
        """The session's effective thread settings."""
        from o2vmap.perception.threads import session_threads

        return session_threads(self._session)

    def hidden_states(self, ids: npt.NDArray[np.int64], mask: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The last hidden state ``(T, L, D)`` float32 of token ids and attention mask ``(T, L)``."""
        x, bias = self._embed(ids, mask)
        t, length = ids.shape
        (hidden,) = self._session.run(None, {"x": x.reshape(t, length, self.dim), "bias": bias})
        return np.asarray(hidden, np.float32)
