"""Labelled points of a map and their k-NN transfer to ground-truth vertices, against plain references."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from o2vmap.eval.labels3d import check_template, leaf_classes, majority_vote, transfer_labels


def _plain_majority(row: list[int]) -> int:
    counts = Counter(row)
    best = max(counts.values())
    return min(v for v, n in counts.items() if n == best)


def test_majority_vote_matches_a_plain_loop() -> None:
    rng = np.random.default_rng(1)
    for k in (1, 2, 3, 5, 8):
        labels = rng.integers(0, 4, size=(300, k))
        expected = [_plain_majority(r) for r in labels.tolist()]
        assert majority_vote(labels).tolist() == expected
    assert majority_vote(np.array([[3, 1, 3, 1, 2]])).tolist() == [1]  # tie: the smaller class (torch.mode)


def test_transfer_matches_brute_force_nearest_neighbours() -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, size=(400, 3))
    labels = rng.integers(-1, 5, size=400)
    vertices = rng.uniform(-1, 1, size=(250, 3))
    pred, dist = transfer_labels(points, labels, vertices, k=5)
    keep = labels >= 0
    d = np.linalg.norm(vertices[:, None, :] - points[keep][None, :, :], axis=2)
    order = np.argsort(d, axis=1, kind="stable")[:, :5]
    expected = [_plain_majority(labels[keep][row].tolist()) for row in order]
    assert pred.tolist() == expected
    np.testing.assert_allclose(dist, d.min(axis=1))
    # fewer labelled points than k: all of them vote
    few, _ = transfer_labels(points[:3], np.array([2, 2, 0]), vertices[:4], k=5)
    assert few.tolist() == [2, 2, 2, 2]


def test_transfer_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="no labelled point"):
        transfer_labels(np.zeros((3, 3)), np.full(3, -1), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="k: expected >= 1"):
        transfer_labels(np.zeros((3, 3)), np.zeros(3, int), np.zeros((2, 3)), k=0)
    with pytest.raises(ValueError, match="vertices"):
        transfer_labels(np.zeros((3, 3)), np.zeros(3, int), np.zeros((2, 2)))
    assert transfer_labels(np.zeros((3, 3)), np.zeros(3, int), np.zeros((0, 3)))[0].size == 0


class _FakeMap:
    """relevance() of fixed per-class leaf scores; best scale -1 marks unobserved leaves."""

    def __init__(self, rel: np.ndarray, observed: np.ndarray) -> None:
        self.rel = rel
        self.observed = observed
        self.ids = np.arange(10, 10 + rel.shape[1], dtype=np.int64)[::-1].copy()  # not ascending on purpose
        self.calls = 0

    def relevance(self, text: np.ndarray, negatives: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.calls += 1
        rows = [int(round(t[0])) for t in text]  # the fake text feature carries its class index
        rel = self.rel[rows][:, ::-1]
        best = np.where(self.observed[::-1], 0, -1)[None, :].repeat(len(rows), 0)
        return self.ids, rel.astype(np.float32), best


def _fake_mapper(rel: np.ndarray, observed: np.ndarray) -> SimpleNamespace:
    names = [f"c{i}" for i in range(rel.shape[0])]

    def encode_many(texts: list[str]) -> np.ndarray:
        return np.array([[float(names.index(t.split()[-1]))] for t in texts], dtype=np.float32)

    text = SimpleNamespace(encode_many=encode_many, negative_features=np.zeros((1, 1), np.float32))
    return SimpleNamespace(text=text, voxel_map=_FakeMap(rel, observed))


def test_leaf_classes_is_the_argmax_over_classes_in_chunks() -> None:
    rng = np.random.default_rng(4)
    rel = rng.random((7, 30))
    rel[:, 5] = 0.5  # a tie over all classes: the smallest class index
    observed = rng.random(30) > 0.2
    mapper = _fake_mapper(rel, observed)
    names = [f"c{i}" for i in range(7)]
    for chunk in (1, 3, 64):
        ids, labels = leaf_classes(mapper, names, "a {}", chunk=chunk)
        assert ids.tolist() == list(range(10, 40))
        expected = np.where(observed, np.argmax(rel, axis=0), -1)
        assert labels.tolist() == expected.tolist()
        assert labels[5] in (-1, 0)
    assert mapper.voxel_map.calls == 7 + 3 + 1


def test_template_needs_one_placeholder() -> None:
    assert check_template("This is a photo of a {}") == "This is a photo of a {}"
    for bad in ("no placeholder", "{} and {}", "{0}", "{name}"):
        with pytest.raises(ValueError, match="template"):
            check_template(bad)


def test_leaf_cell_points_fill_each_leaf_at_the_finest_side() -> None:
    from o2vmap.eval.labels3d import leaf_cell_points

    centres = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    sizes = np.array([0.16, 0.08, 0.32])
    labels = np.array([3, 1, 2])
    points, out = leaf_cell_points(centres, sizes, labels)
    # plain reference: per leaf, the centres of its (size / 0.08)^3 cells
    ref_points, ref_labels = [], []
    for c, s, lab in zip(centres, sizes, labels, strict=True):
        n = int(round(s / 0.08))
        for i in range(n):
            for j in range(n):
                for k in range(n):
                    ref_points.append(c - s / 2 + (np.array([i, j, k]) + 0.5) * s / n)
                    ref_labels.append(lab)
    order = np.lexsort(np.round(points, 9).T[::-1])
    ref = np.array(ref_points)
    ref_order = np.lexsort(np.round(ref, 9).T[::-1])
    np.testing.assert_allclose(points[order], ref[ref_order], atol=1e-12)
    assert out[order].tolist() == np.array(ref_labels)[ref_order].tolist()
    assert points.shape[0] == 8 + 1 + 64
    # every point lies inside its leaf
    assert np.all(np.abs(points[out == 3]) < 0.08)
    # a cap on the count coarsens the grid
    few, _ = leaf_cell_points(centres, sizes, labels, max_points=20)
    assert few.shape[0] == 1 + 1 + 8
    assert leaf_cell_points(np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))[0].shape == (0, 3)


def test_surface_points_take_the_class_of_their_leaf() -> None:
    from o2vmap.eval.labels3d import labelled_points

    rel = np.array([[0.9, 0.1, 0.2], [0.1, 0.8, 0.3]])  # leaves 10, 11, 12 (the fake map lists them reversed)
    mapper = _fake_mapper(rel, np.array([True, True, False]))
    vertices = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]], dtype=np.float32)
    leaf_of = {0.0: 10, 1.0: 11, 2.0: 12, 3.0: -1}
    mapper.voxel_map.leaf_of_points = lambda p: np.array([leaf_of[float(x)] for x in p[:, 0]], dtype=np.int64)
    mapper.trainer = None
    with pytest.raises(ValueError, match="needs a run mapped with the neural field"):
        labelled_points(mapper, ["c0", "c1"], "a {}", "surface")
    mapper.trainer = object()
    mapper.mesh = lambda: SimpleNamespace(vertices=vertices)
    out = labelled_points(mapper, ["c0", "c1"], "a {}", "surface")
    assert out.source == "surface" and out.points.shape == (4, 3)
    assert out.labels.tolist() == [0, 1, -1, -1]  # leaf 12 never observed, the last vertex in no leaf
    with pytest.raises(ValueError, match="source: expected one of"):
        labelled_points(mapper, ["c0", "c1"], "a {}", "mesh")
