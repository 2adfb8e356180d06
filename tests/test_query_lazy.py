"""A run loaded for queries builds only what a text query needs: the text encoder (cached), no image model, no field."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from o2vmap.io.run_access import load_run_for_queries
from o2vmap.io.run_folder import load_mapper
from o2vmap.perception.registry import build_text_embedder
from o2vmap.perception.sentence import get_sentence_encoder
from o2vmap.perception.text_only import QueryCache, TextOnlyEmbedder

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "tests" / "data" / "run_v1"
EXPECTED = json.loads((ROOT / "tests" / "data" / "run_v1_expected.json").read_text())


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("O2VMAP_CACHE", str(tmp_path / "cache"))


def test_a_run_loaded_for_queries_answers_without_its_field_or_image_model() -> None:
    mapper, _ = load_run_for_queries(RUN)
    assert isinstance(mapper.embedder, TextOnlyEmbedder) and mapper.embedder.name == "oracle"
    assert mapper.simulated and not mapper.field_loaded
    eager, _ = load_mapper(RUN)
    for text in EXPECTED["queries"]:
        lazy_hits, eager_hits = mapper.query(text, top_k=3), eager.query(text, top_k=3)
        assert [h.id for h in lazy_hits] == [h.id for h in eager_hits], text
        assert [h.score for h in lazy_hits] == pytest.approx([h.score for h in eager_hits], abs=1e-6), text
    assert not mapper.field_loaded  # queries never touched the field
    trainer = mapper.trainer  # rendering, colors or the mesh build it on first use
    assert mapper.field_loaded and trainer is mapper.trainer
    assert trainer.frames_seen == eager.trainer.frames_seen
    for name, tensor in eager.trainer.field.state_dict().items():
        assert np.array_equal(trainer.field.state_dict()[name].numpy(), tensor.numpy()), name
    with pytest.raises(RuntimeError, match="text queries only"):
        mapper.embedder.encode_masks(np.zeros((4, 4, 3), np.uint8), None)  # type: ignore[arg-type]


def test_the_query_cache_serves_phrases_without_the_model(tmp_path: Path) -> None:
    first = build_text_embedder("conse")
    assert isinstance(first, TextOnlyEmbedder) and not first.loaded
    texts = ["a red mug", "object", "a red mug"]
    a = first.encode_text(texts)
    assert first.loaded and a.shape == (3, 384) and np.array_equal(a[0], a[2])
    reference = get_sentence_encoder(backend="transformers").encode(texts)  # what ConSE's encode_text gives
    assert np.abs(a - reference).max() < 1e-6
    second = build_text_embedder("conse")  # a new process would read the same file
    b = second.encode_text(["object", "a red mug"])
    assert not second.loaded  # every phrase came from the cache file
    assert np.array_equal(b, a[[1, 0]])
    second.encode_text(["a chair"])
    assert second.loaded
    # another encoder identity has a cache of its own
    other = build_text_embedder("oracle")
    assert other.cache is not None and other.cache.path != first.cache.path  # type: ignore[union-attr]


def test_a_broken_or_unwritable_cache_is_not_an_error(tmp_path: Path) -> None:
    folder = tmp_path / "queries"
    cache = QueryCache("x", folder)
    cache.put({"a": np.ones(3, np.float32), "b": np.zeros(3, np.float32)})
    assert len(cache.get(["a", "b"])) == 2  # served from memory while the files are written
    cache.flush()
    again = QueryCache("x", folder)
    assert len(again) == 2 and np.array_equal(again.get(["a", "c"])["a"], np.ones(3)) and "c" not in again.get(["c"])
    assert len(QueryCache("y", folder)) == 0  # another encoder identity
    next(cache.path.glob("*.npz")).write_bytes(b"not an npz")
    assert len(QueryCache("x", folder).get(["a", "b"])) == 1  # the broken phrase counts as not cached
    blocked = tmp_path / "file"
    blocked.write_text("")
    stuck = QueryCache("y", blocked)  # its folder is under a file: writes fail, the phrase stays in memory
    stuck.put({"b": np.zeros(3, np.float32)})
    stuck.flush()
    assert len(stuck) == 1 and not stuck.path.exists() and "b" in stuck.get(["b"])


def test_a_failing_background_write_neither_hangs_nor_loses_the_phrase(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise ValueError("not writable here")

    monkeypatch.setattr(np, "savez", broken)
    cache = QueryCache("z", tmp_path / "queries")
    cache.put({"a": np.ones(3, np.float32)})
    cache.put({"b": np.zeros(3, np.float32)})  # the writer lived on after the first failure
    done = threading.Thread(target=cache.flush, daemon=True)
    done.start()
    done.join(timeout=10)
    assert not done.is_alive(), "flush hung on a failed write"
    assert len(cache) == 2 and set(cache.get(["a", "b"])) == {"a", "b"}


def test_o2vmap_query_imports_neither_torch_nor_transformers(tmp_path: Path) -> None:
    code = (
        "import sys; from o2vmap import cli; code = cli.main(['query', sys.argv[1], 'mug', '--json']); "
        "print(sorted(m for m in ('torch', 'transformers', 'open_clip') if m in sys.modules)); sys.exit(code)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT / "python"), "O2VMAP_CACHE": str(tmp_path / "c")}
    for _ in range(2):  # the first fills the query cache, the second loads no text model
        out = subprocess.run([sys.executable, "-c", code, str(RUN)], capture_output=True, text=True, env=env)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip().splitlines()[-1] == "[]"
        hits = json.loads("\n".join(out.stdout.strip().splitlines()[:-1]))
        recorded = EXPECTED["queries"]["mug"]
        assert hits[0]["id"] == recorded[0]["id"] and hits[0]["score"] == pytest.approx(recorded[0]["score"], abs=1e-4)
