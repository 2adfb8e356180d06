"""The numpy BERT sentence encoder (no torch, no transformers) against transformers' model on the shipped weights.

Tolerance: 1e-6 per embedding component (both are unit vectors of float32; the measured difference is about 2e-7).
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
    assert choose_backend(model_dir, "cpu") == "numpy"
    assert choose_backend(model_dir, "cuda") == "transformers"
    assert choose_backend(tmp_path, "cpu") == "transformers"  # no BERT checkpoint there
    assert not bert_text.supports(tmp_path)
    with pytest.raises(ValueError, match="backend"):
        choose_backend(model_dir, "cuda", "numpy")
    with pytest.raises(ValueError, match="backend"):
        choose_backend(model_dir, "cpu", "onnx")
    with pytest.raises(ValueError, match="not a BERT checkpoint"):
        (tmp_path / "config.json").write_text('{"model_type": "gpt2"}')
        for name in ("tokenizer.json", "model.safetensors"):
            (tmp_path / name).write_bytes(b"")
        bert_text.BertTextEncoder(tmp_path)


def test_the_numpy_path_imports_neither_torch_nor_transformers(model_dir: Path):
    code = (
        "import sys; from o2vmap.perception.sentence import get_sentence_encoder; "
        "e = get_sentence_encoder(); v = e.encode(['a mug']); "
        "assert e.backend == 'numpy' and v.shape == (1, 384); "
        "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={"PYTHONPATH": str(root / "python")}
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
