"""The light BERT sentence encoders (numpy; onnxruntime, no torch, no transformers, no onnx import) against
transformers' model on the shipped weights.

Tolerance: 1e-6 per embedding component (all are unit vectors of float32; the measured difference is about 2e-7).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from o2vmap.perception import bert_text
from o2vmap.perception.sentence import SentenceEncoder, choose_backend, packaged_model_dir

TEXTS = [
    "a red mug on the table",
    "chair",
    "a photo of a kitchen counter with a sink",
    "object",
    "things",
    "stuff",
    "texture",
    "",
    "Ünïcödé straße, 東京 and emoji 🙂",
    "word " * 300,  # longer than the 128 tokens both truncate to
]


@pytest.fixture(scope="module")
def model_dir() -> Path:
    try:
        return packaged_model_dir()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def transformers_encoder(model_dir: Path) -> SentenceEncoder:
    pytest.importorskip("transformers")
    return SentenceEncoder(model_dir, backend="transformers")


def test_the_numpy_path_gives_the_transformers_embeddings(model_dir: Path, transformers_encoder: SentenceEncoder):
    light = SentenceEncoder(model_dir, backend="numpy")
    assert light.backend == "numpy" and transformers_encoder.backend == "transformers"
    a, b = light.encode(TEXTS), transformers_encoder.encode(TEXTS)
    assert a.shape == b.shape == (len(TEXTS), 384) and a.dtype == np.float32
    assert np.abs(a - b).max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    # the top match of every text among the others is the same in both (the ranking a query sees)
    assert np.array_equal(np.argsort(a @ a.T, axis=1)[:, -2], np.argsort(b @ b.T, axis=1)[:, -2])


def test_the_onnxruntime_path_gives_the_transformers_and_numpy_embeddings(
    model_dir: Path, transformers_encoder: SentenceEncoder
):
    pytest.importorskip("onnxruntime")
    fast = SentenceEncoder(model_dir, backend="onnxruntime")
    assert fast.backend == "onnxruntime"
    a, b = fast.encode(TEXTS), transformers_encoder.encode(TEXTS)
    assert a.shape == b.shape == (len(TEXTS), 384) and a.dtype == np.float32
    assert np.abs(a - b).max() < 1e-6
    numpy_path = bert_text.BertTextEncoder(model_dir)
    assert np.abs(a - numpy_path.encode(TEXTS)).max() < 1e-6
    # the hidden states themselves, padded batch included (values up to about 10: float32 rounding of 6 blocks)
    ids, mask = numpy_path.tokenize(TEXTS[:4])
    np.testing.assert_allclose(fast._light.hidden_states(ids, mask), numpy_path.hidden_states(ids, mask), atol=1e-4)
    assert np.array_equal(np.argsort(a @ a.T, axis=1)[:, -2], np.argsort(b @ b.T, axis=1)[:, -2])
    assert fast._light.threads() == {"intra_op": 1, "inter_op": 1, "spinning": False}
    with pytest.raises(ValueError, match="threads"):
        from o2vmap.perception.bert_onnx import OnnxBertTextEncoder

        OnnxBertTextEncoder(model_dir, threads=0)


def test_the_onnx_bytes_are_a_valid_model(model_dir: Path):
    onnx = pytest.importorskip("onnx")
    from o2vmap.perception.bert_onnx import OPSET, model_bytes

    model = onnx.load_model_from_string(model_bytes(bert_text.BertTextEncoder(model_dir)))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version == OPSET and model.graph.output[0].name == "hidden"
    ops = {n.op_type for n in model.graph.node}
    assert {"MatMul", "LayerNormalization", "Softmax", "Erf", "Split"} <= ops


def test_the_onnx_writer_encodes_attributes_and_refuses_other_types():
    onnx = pytest.importorskip("onnx")
    from o2vmap.perception.onnx_proto import GraphWriter

    g = GraphWriter()
    shape = g.const("shape", np.array([-1, 2], np.int64))
    y = g.node("Reshape", ["x", shape], "r")
    y = g.node("LeakyRelu", [y], "y", alpha=0.25)
    g.node("Transpose", [y], "z", perm=[1, 0])
    g.node("Flatten", ["z"], "f", axis=0)
    model = onnx.load_model_from_string(g.model("t", [("x", np.float32, [4])], [("f", np.float32, [1, 4])]))
    onnx.checker.check_model(model, full_check=True)
    attrs = {a.name: onnx.helper.get_attribute_value(a) for n in model.graph.node for a in n.attribute}
    assert attrs == {"alpha": 0.25, "perm": [1, 0], "axis": 0}
    assert list(onnx.numpy_helper.to_array(model.graph.initializer[0])) == [-1, 2]
    import onnxruntime as ort

    (out,) = ort.InferenceSession(model.SerializeToString()).run(None, {"x": np.array([1, -2, 3, -4], np.float32)})
    np.testing.assert_allclose(out, [[1, 3, -0.5, -1]])
    with pytest.raises(TypeError, match="float32 or int64"):
        g.const("bad", np.zeros(2, np.float16))
    with pytest.raises(TypeError, match="attribute flag"):
        g.node("Relu", ["x"], "o", flag=True)


def test_batches_pad_without_changing_an_embedding(model_dir: Path):
    enc = bert_text.BertTextEncoder(model_dir)
    alone = np.stack([enc.encode([t])[0] for t in TEXTS[:4]])
    together = enc.encode(TEXTS[:4])
    in_pairs = enc.encode(TEXTS[:4], batch_size=2)
    assert np.abs(alone - together).max() < 1e-6 and np.abs(alone - in_pairs).max() < 1e-6
    ids, mask = enc.tokenize(TEXTS[-1:])
    assert ids.shape == (1, bert_text.MAX_LENGTH) and mask.all()
    with pytest.raises(ValueError, match="batch_size"):
        enc.encode(["x"], batch_size=0)


def test_erf_and_gelu_match_the_exact_functions():
    x = np.concatenate([np.linspace(-8, 8, 160001), [0.0, -0.0, 1e-9, 3.9999, 4.0, 4.5, -40.0, 40.0]])
    exact = np.array([math.erf(float(v)) for v in x])
    assert np.abs(bert_text.erf(x) - exact).max() < 1e-7
    assert bert_text.erf(np.array([0.0]))[0] == 0.0 and np.all(np.abs(bert_text.erf(x)) <= 1.0)
    g = np.linspace(-8, 8, 4001).astype(np.float32)
    g64 = g.astype(np.float64)
    exact_gelu = np.array([0.5 * v * (1 + math.erf(v / math.sqrt(2))) for v in g64])
    # erf's error (halved, times |x|) plus the float32 rounding of the result: |x| x 1.2e-7, as float32 arithmetic
    # of the formula (torch's gelu) makes
    assert np.all(np.abs(bert_text.gelu(g) - exact_gelu) <= 1.2e-7 * np.maximum(np.abs(g64), 1.0))


def test_auto_picks_numpy_on_the_cpu_and_refuses_numpy_elsewhere(model_dir: Path, tmp_path: Path):
    assert choose_backend(model_dir, "cpu") == "onnxruntime"  # installed with the package
    assert choose_backend(model_dir, "cpu", "numpy") == "numpy"
    assert choose_backend(model_dir, "cuda") == "transformers"
    assert choose_backend(tmp_path, "cpu") == "transformers"  # no BERT checkpoint there
    assert not bert_text.supports(tmp_path)
    for light in ("numpy", "onnxruntime"):
        with pytest.raises(ValueError, match="backend"):
            choose_backend(model_dir, "cuda", light)
    with pytest.raises(ValueError, match="backend"):
        choose_backend(model_dir, "cpu", "onnx")
    with pytest.raises(ValueError, match="not a BERT checkpoint"):
        (tmp_path / "config.json").write_text('{"model_type": "gpt2"}')
        for name in ("tokenizer.json", "model.safetensors"):
            (tmp_path / name).write_bytes(b"")
        bert_text.BertTextEncoder(tmp_path)


@pytest.mark.parametrize("backend", ["numpy", "onnxruntime"])
def test_the_light_paths_import_neither_torch_nor_transformers_nor_onnx(model_dir: Path, backend: str):
    code = (
        "import sys; from o2vmap.perception.sentence import get_sentence_encoder; "
        f"e = get_sentence_encoder(backend={backend!r}); v = e.encode(['a mug']); "
        f"assert e.backend == {backend!r} and v.shape == (1, 384); "
        "print(sorted(m for m in ('torch', 'transformers', 'onnx') if m in sys.modules))"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={"PYTHONPATH": str(root / "python")}
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
