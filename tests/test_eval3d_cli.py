"""``o2vmap eval-3d`` end to end on a tiny simulated scene, checked by an independent metric; the sim's 3D gt.

The scene: 10 frames at 80x60 of ``tabletop``; mapped with the gt segmenter and the oracle embedder (SIMULATED
features from ground truth, no model weights), no field; scored with ``--protocol custom`` on the ground truth
``o2vmap sim make`` writes into ``gt/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval3d_reference import plain_scores

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
pytest.importorskip("plyfile", reason="eval-3d reads PLY with plyfile (pip install 'o2vmap[eval3d]')")

from o2vmap import cli  # noqa: E402
from o2vmap.datasets.sim import Simulator  # noqa: E402
from o2vmap.datasets.sim_gt3d import sample_object_surface  # noqa: E402
from o2vmap.eval.eval3d import load_ground_truth  # noqa: E402

FRAMES, WIDTH, HEIGHT = 10, 80, 60
SETTINGS = [
    "perception.segmenter=gt",
    "perception.embedder=oracle",
    "perception.background=false",
    "perception.min_mask_area=0",
    "core.instance_min_points=5",
    "semantic_every=2",
    "field.enabled=false",
]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scene") / "tabletop"
    assert cli.main(["sim", "make", str(root), "--frames", str(FRAMES), "--size", f"{WIDTH}x{HEIGHT}"]) == 0
    return root


@pytest.fixture(scope="module")
def run_dir(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "run"
    args = ["map", str(scene), "--out", str(out), "--quiet"]
    for item in SETTINGS:
        args += ["--set", item]
    assert cli.main(args) == 0
    return out


def test_sim_make_writes_object_surface_ground_truth(scene: Path) -> None:
    gt = load_ground_truth("custom", scene / "gt")
    labelled = json.loads((scene / "gt" / "objects.json").read_text())
    objects = {i: o for i, o in labelled.items() if o["asset"] != "room"}  # the room's surfaces are not sampled
    names = sorted({o["class"] for o in objects.values()})
    assert list(gt.protocol.class_names) == names
    assert (gt.labels >= 0).all() and gt.vertices.shape[0] > 1000
    counts = np.bincount(gt.labels, minlength=len(names))
    assert (counts > 50).all(), dict(zip(names, counts.tolist(), strict=True))
    # every point of a class lies on (inside the AABB of) an object of that class
    for c, name in enumerate(names):
        pts = gt.vertices[gt.labels == c]
        inside = np.zeros(pts.shape[0], dtype=bool)
        for o in objects.values():
            if o["class"] == name:
                m = float(o["visual_margin"]) + 0.01
                lo, hi = np.array(o["aabb_min"]) - m, np.array(o["aabb_max"]) + m
                inside |= np.all((pts >= lo) & (pts <= hi), axis=1)
        assert inside.all(), f"{name}: {int((~inside).sum())} points off its objects' boxes"
    # the points are thinned to about one per 1.5 cm cell: no two closer than a few mm in bulk
    from scipy.spatial import cKDTree

    d, _ = cKDTree(gt.vertices).query(gt.vertices, k=2)
    assert np.median(d[:, 1]) > 0.005


def test_surface_sampling_is_deterministic_and_leaves_the_scene_as_it_was() -> None:
    with Simulator("tabletop", seed=0, width=WIDTH, height=HEIGHT) as sim:
        pose = sim.poses(4)[2]
        before = sim.render(pose)
        mug = next(i for i, o in enumerate(sim.objects) if o.cls == "mug")
        first = sample_object_surface(sim, mug)
        after = sim.render(pose)
    np.testing.assert_array_equal(before.depth, after.depth)
    np.testing.assert_array_equal(before.instances, after.instances)
    with Simulator("tabletop", seed=0, width=WIDTH, height=HEIGHT) as sim:
        again = sample_object_surface(sim, mug)
    np.testing.assert_array_equal(first, again)
    assert first.shape[0] > 50


def test_eval3d_custom_report_agrees_with_an_independent_metric(
    scene: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report_path, pred_path = tmp_path / "report.json", tmp_path / "pred.txt"
    args = ["eval-3d", str(run_dir), "--protocol", "custom", "--gt", str(scene / "gt")]
    args += ["--out", str(report_path), "--pred-labels", str(pred_path)]
    assert cli.main(args) == 0
    assert "custom: mIoU" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    gt_labels = [int(x) for x in (scene / "gt" / "labels.txt").read_text().split()]
    pred = [int(x) for x in pred_path.read_text().split()]
    classes = (scene / "gt" / "classes.txt").read_text().splitlines()
    assert len(pred) == len(gt_labels) and all(-1 <= p < len(classes) for p in pred)
    ref = plain_scores(gt_labels, pred, len(classes))
    for key in ("miou", "macc", "fmiou", "fmacc"):
        assert 0.0 <= report[key] <= 1.0
        assert report[key] == pytest.approx(ref[key], abs=1e-6), key
    for c, name in enumerate(classes):
        if report["per_class"][name]["iou"] is not None:
            assert report["per_class"][name]["iou"] == pytest.approx(ref["iou"][c], abs=1e-6)
            assert report["per_class"][name]["acc"] == pytest.approx(ref["acc"][c], abs=1e-6)
    assert report["template"] == "This is a photo of a {}" and report["point_source"] == "leaves" and report["k"] == 5
    assert report["rule"].startswith("argmax") and "all of the protocol's classes" in report["rule"]
    assert report["simulated_features"] is True and report["embedder"] == "oracle"
    assert report["labelled_points"] > 0 and report["predicted_classes"] >= 2
    # oracle features on 10 tiny frames: well above chance (1/6), the same order as the bar (>= 0.5 at 160x120)
    assert report["miou"] > 0.3, report["miou"]


def test_eval3d_options_change_what_they_say(scene: Path, run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "k1.json"
    base = ["eval-3d", str(run_dir), "--protocol", "custom", "--gt", str(scene / "gt")]
    assert cli.main([*base, "--out", str(out), "--k", "1", "--template", "{}"]) == 0
    report = json.loads(out.read_text())
    assert report["k"] == 1 and report["template"] == "{}" and report["prompts"][0] == report["classes"][0]


def test_eval3d_bad_arguments_fail_with_a_message(
    scene: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["eval-3d", str(run_dir), "--protocol", "custom", "--gt", str(scene / "gt"), "--out", str(tmp_path / "r")]
    cases = [
        ([*base, "--points", "surface"], "needs a run mapped with the neural field"),
        ([*base, "--k", "0"], "--k: expected >= 1"),
        ([*base, "--template", "no slot"], "--template: expected text with exactly one {}"),
        ([*base, "--tsv", "x.tsv"], "--tsv: applies to --protocol scannet200 only"),
        (
            ["eval-3d", str(tmp_path / "nope"), "--protocol", "custom", "--gt", str(scene / "gt"), "--out", "r.json"],
            "nope",
        ),
        (["eval-3d", str(run_dir), "--protocol", "replica", "--gt", str(scene), "--out", "r.json"], "--gt: no Replica"),
    ]
    for args, message in cases:
        assert cli.main(args) == 1, args
        assert message in capsys.readouterr().err, args
    assert not (tmp_path / "r").exists()
