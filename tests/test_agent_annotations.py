"""Instance annotations without a map: the file format (io/annotations.py), the query fusion rule against a plain
reference (semantic/annotations.py), and the chat client's image messages.
"""

from __future__ import annotations

import base64
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from o2vmap.agent.chat import image_message, redact_images
from o2vmap.io import annotations as io_annotations
from o2vmap.io.annotations import (
    ANNOTATIONS_FILE,
    AnnotationsError,
    AnnotationSet,
    append_annotations,
    make_annotation,
    read_annotations,
    write_annotations,
)
from o2vmap.perception.relevancy import relevancy
from o2vmap.semantic.annotations import FOUND_RELEVANCY, fuse_annotations, instance_hits
from o2vmap.semantic.queries import InstanceHit

DIM = 8


def _unit(rng: np.random.Generator, n: int, dim: int = DIM) -> np.ndarray:
    x = rng.normal(size=(n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _annotation(object_id: int, text: str, seed: int = 0, time: str | None = None) -> io_annotations.Annotation:
    rng = np.random.default_rng(seed)
    return make_annotation(object_id, text, rng.normal(size=DIM), np.eye(4), time=time, source={"model": "m"})


# ---------------------------------------------------------------------- the file


def test_round_trip_is_exact(tmp_path: Path) -> None:
    first = _annotation(3, "a world map", 1, time="2025-01-01T00:00:00.000000Z")
    pose = np.eye(4)
    pose[:3, 3] = [0.1, -2.0, 1.25]
    second = make_annotation(5, "  a calendar for March  ", np.arange(1, DIM + 1), pose)
    write_annotations(tmp_path, AnnotationSet([first, second], "oracle", DIM))
    back = read_annotations(tmp_path)
    assert (back.embedder, back.feature_dim, len(back)) == ("oracle", DIM, 2)
    for a, b in zip(back.annotations, [first, second], strict=True):
        assert (a.uid, a.object_id, a.text, a.time, a.source) == (b.uid, b.object_id, b.text, b.time, b.source)
        assert np.array_equal(a.embedding, b.embedding) and a.embedding.dtype == np.float32
        assert np.array_equal(a.pose, b.pose)
    assert back.annotations[1].text == "a calendar for March"
    assert np.isclose(np.linalg.norm(back.annotations[1].embedding), 1.0)
    assert [a.text for a in back.for_object(3)] == ["a world map"]
    ids, feats = back.arrays()
    assert ids.tolist() == [3, 5] and feats.shape == (2, DIM)
    assert read_annotations(tmp_path / "elsewhere").annotations == []  # no file yet: none


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("{not json", "not valid JSON"),
        ('{"format": "other", "version": 1, "annotations": []}', "not an o2vmap annotations file"),
        ('{"format": "o2vmap-annotations", "version": 2, "annotations": []}', "version 2, this o2vmap reads version 1"),
        ('{"format": "o2vmap-annotations", "version": 1, "annotations": {}}', "'annotations' is not a list"),
        ('{"format": "o2vmap-annotations", "version": 1, "feature_dim": 0, "annotations": []}', "feature_dim"),
    ],
)
def test_bad_files_name_the_file_and_the_fault(tmp_path: Path, content: str, fragment: str) -> None:
    (tmp_path / ANNOTATIONS_FILE).write_text(content)
    with pytest.raises(AnnotationsError, match=str(tmp_path / ANNOTATIONS_FILE).replace(".", r"\.")) as error:
        read_annotations(tmp_path)
    assert fragment in str(error.value)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"object_id": -1}, "object_id"),
        ({"object_id": True}, "object_id"),
        ({"text": " "}, "text"),
        ({"embedding": [0.0] * DIM}, "embedding: expected a non-zero vector"),
        ({"embedding": [1.0, float("nan")] + [0.0] * (DIM - 2)}, "embedding: expected finite numbers"),
        ({"embedding": [[1.0] * DIM]}, "embedding: expected a flat list"),
        ({"embedding": "abc"}, "embedding: expected"),
        ({"pose": [1.0] * 15}, "pose: expected 16 numbers"),
        ({"time": 3}, "time"),
        ({"uid": ""}, "uid"),
        ({"source": []}, "source"),
        ({"embedding": [1.0] * (DIM + 1)}, "8 values expected|the file's feature_dim is 8"),
    ],
)
def test_bad_records_are_named(tmp_path: Path, change: dict, field: str) -> None:
    record = _annotation(1, "a map").to_json() | change
    data = {"format": "o2vmap-annotations", "version": 1, "embedder": "e", "feature_dim": DIM, "annotations": [record]}
    (tmp_path / ANNOTATIONS_FILE).write_text(json.dumps(data))
    with pytest.raises(AnnotationsError, match="annotations\\[0\\]") as error:
        read_annotations(tmp_path)
    assert any(part in str(error.value) for part in field.split("|")), str(error.value)


def test_append_keeps_a_concurrent_writers_records(tmp_path: Path) -> None:
    mine, theirs = _annotation(1, "mine", 1), _annotation(2, "theirs", 2)
    append_annotations(tmp_path, [mine], embedder="e", feature_dim=DIM)
    append_annotations(tmp_path, [theirs], embedder="e", feature_dim=DIM)  # another process, same folder
    merged = append_annotations(tmp_path, [mine], embedder="e", feature_dim=DIM)  # no duplicate by uid
    assert [a.text for a in merged.annotations] == ["mine", "theirs"]
    assert [a.text for a in read_annotations(tmp_path).annotations] == ["mine", "theirs"]
    with pytest.raises(AnnotationsError, match="embedder 'e' \\(8-d\\), not 'other'"):
        append_annotations(tmp_path, [theirs], embedder="other", feature_dim=DIM)
    with pytest.raises(FileNotFoundError, match="run_dir"):
        append_annotations(tmp_path / "missing", [mine], embedder="e", feature_dim=DIM)


def test_a_failed_write_keeps_the_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    append_annotations(tmp_path, [_annotation(1, "first")], embedder="e", feature_dim=DIM)
    before = (tmp_path / ANNOTATIONS_FILE).read_bytes()

    def full_disk(*args: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        append_annotations(tmp_path, [_annotation(2, "second")], embedder="e", feature_dim=DIM)
    monkeypatch.undo()
    assert (tmp_path / ANNOTATIONS_FILE).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [ANNOTATIONS_FILE]  # no temporary file left


# ---------------------------------------------------------------------- the fusion rule


def _hits(table: dict[str, np.ndarray], text: np.ndarray, negatives: np.ndarray, k: int) -> list[InstanceHit]:
    """The map's cosine top-k of a table (what query_instances returns)."""
    scores = table["features"] @ text
    order = np.lexsort((table["ids"], -scores))[:k]
    rel = relevancy(table["features"][order], text, negatives)[:, 0]
    return [
        InstanceHit(
            int(table["ids"][i]),
            float(scores[i]),
            table["centroids"][i],
            table["extent_min"][i],
            table["extent_max"][i],
            float(r),
        )
        for i, r in zip(order, rel, strict=True)
    ]


def _reference(hits, table, ann_ids, ann_feats, text, negatives, k):
    """The documented rule, stated plainly: per instance, r_ann = best annotation relevancy; matched when
    r_ann > max(r_inst, 0.5); instance-matched hits keep their order; each annotation-matched instance (by descending
    r_ann, ties by id) goes before the first instance-matched hit whose relevancy is not above its r_ann."""
    r_ann: dict[int, tuple[float, int]] = {}
    for index, (ident, feature) in enumerate(zip(ann_ids, ann_feats, strict=True)):
        value = float(relevancy(feature[None], text, negatives)[0, 0])
        if int(ident) not in r_ann or value > r_ann[int(ident)][0]:
            r_ann[int(ident)] = (value, index)
    r_inst = {
        int(i): float(relevancy(f[None], text, negatives)[0, 0])
        for i, f in zip(table["ids"], table["features"], strict=True)
    }
    matched = sorted(
        ((v, i) for i, (v, _) in r_ann.items() if i in r_inst and v > max(r_inst[i], FOUND_RELEVANCY)),
        key=lambda t: (-t[0], t[1]),
    )
    taken = {i for _, i in matched}
    plain = [(h.id, h.relevancy if math.isfinite(h.relevancy) else 0.0) for h in hits if h.id not in taken]
    for value, ident in matched:
        position = next((j for j, (_, r) in enumerate(plain) if r <= value), len(plain))
        plain.insert(position, (ident, math.inf))  # inf: later annotation-matched ones go after it
    return [(i, "annotation" if r == math.inf else "instance") for i, r in plain][:k]


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    instances=st.integers(1, 12),
    annotations=st.integers(0, 8),
    top_k=st.integers(1, 6),
    copy_query=st.booleans(),
)
def test_fusion_matches_the_plain_rule(
    seed: int, instances: int, annotations: int, top_k: int, copy_query: bool
) -> None:
    rng = np.random.default_rng(seed)
    table = {
        "ids": np.arange(instances, dtype=np.int64),
        "features": _unit(rng, instances),
        "centroids": rng.normal(size=(instances, 3)).astype(np.float32),
        "extent_min": np.zeros((instances, 3), np.float32),
        "extent_max": np.ones((instances, 3), np.float32),
    }
    negatives = _unit(rng, 3)
    text = _unit(rng, 1)[0]
    ann_ids = rng.integers(0, instances + 1, size=annotations)  # id == instances: not in the table (ignored)
    ann_feats = _unit(rng, annotations)
    if copy_query and annotations:
        ann_feats[0] = text  # an annotation that says what is asked
    hits = _hits(table, text, negatives, top_k)
    fused = fuse_annotations(hits, table, ann_ids, ann_feats, text, negatives, top_k)
    expected = _reference(hits, table, ann_ids, ann_feats, text, negatives, top_k)
    assert [(f.id, f.matched) for f in fused] == expected
    for f in fused:
        if f.matched == "annotation":
            assert f.relevancy == f.annotation_relevancy > max(f.hit.relevancy, FOUND_RELEVANCY)
            assert np.allclose(f.hit.centroid, table["centroids"][f.id])
        else:
            assert f.relevancy == f.hit.relevancy


def test_no_annotations_give_exactly_the_maps_answer() -> None:
    rng = np.random.default_rng(0)
    table = {"ids": np.arange(5), "features": _unit(rng, 5), "centroids": np.zeros((5, 3), np.float32)}
    table |= {"extent_min": np.zeros((5, 3), np.float32), "extent_max": np.zeros((5, 3), np.float32)}
    negatives, text = _unit(rng, 2), _unit(rng, 1)[0]
    hits = _hits(table, text, negatives, 3)
    for fused in (
        fuse_annotations(hits, None, np.zeros(0), np.zeros((0, DIM)), text, negatives, 3),
        instance_hits(hits),
    ):
        assert [f.hit for f in fused] == hits and all(f.matched == "instance" for f in fused)
        assert [f.relevancy for f in fused] == [h.relevancy for h in hits]
    # an annotation no better than the negatives changes nothing
    weak = negatives[:1].copy()
    fused = fuse_annotations(hits, table, np.array([hits[-1].id]), weak, text, negatives, 3, ["stuff"])
    assert [f.hit for f in fused] == hits and all(f.matched == "instance" for f in fused)
    assert fused[-1].annotation == "stuff" and fused[-1].annotation_relevancy <= FOUND_RELEVANCY
    # one that says what is asked brings its instance to the top, from outside the top-k
    outside = next(int(i) for i in table["ids"] if int(i) not in {h.id for h in hits})
    fused = fuse_annotations(hits, table, np.array([outside]), text[None], text, negatives, 3, ["it"])
    assert fused[0].id == outside and fused[0].matched == "annotation" and fused[0].annotation == "it"
    assert [f.hit for f in fused[1:]] == hits[:2]
    json.dumps(fused[0].to_json(), allow_nan=False)


def test_fusion_refuses_mismatched_arguments() -> None:
    rng = np.random.default_rng(1)
    text, negatives = _unit(rng, 1)[0], _unit(rng, 2)
    with pytest.raises(ValueError, match="^top_k:"):
        fuse_annotations([], None, np.zeros(0), np.zeros((0, DIM)), text, negatives, 0)
    with pytest.raises(ValueError, match="^annotation_features:"):
        fuse_annotations([], {"ids": np.arange(1)}, np.array([0, 1]), _unit(rng, 1), text, negatives, 3)
    with pytest.raises(ValueError, match="^table:"):
        fuse_annotations([], None, np.array([0]), _unit(rng, 1), text, negatives, 3)
    with pytest.raises(ValueError, match="^annotation_texts:"):
        fuse_annotations([], {"ids": np.arange(1)}, np.array([0]), _unit(rng, 1), text, negatives, 3, ["a", "b"])


# ---------------------------------------------------------------------- image messages


def test_image_message_and_redaction() -> None:
    import cv2

    image = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
    png = cv2.imencode(".png", image)[1].tobytes()
    message = image_message("what is it?", png)
    text, part = message["content"]
    assert message["role"] == "user" and text == {"type": "text", "text": "what is it?"}
    assert part["type"] == "image_url" and part["image_url"]["url"].startswith("data:image/png;base64,")
    decoded = base64.b64decode(part["image_url"]["url"].split(",", 1)[1])
    assert decoded == png and np.array_equal(cv2.imdecode(np.frombuffer(decoded, np.uint8), cv2.IMREAD_COLOR), image)
    (redacted,) = redact_images([message])
    assert redacted["content"][1]["image_url"]["url"] == f"<image/png, {len(png)} bytes>"
    assert message["content"][1]["image_url"]["url"].startswith("data:")  # the original is untouched
    with pytest.raises(ValueError, match="^png:"):
        image_message("x", b"GIF89a")
