"""``o2vmap export``: a GLB mesh that trimesh opens with vertex colors, points that Open3D's tensor reader and trimesh
both load with their instance / label / relevance fields, and instance boxes with top labels.

The run: 8 frames at 64x48 of the ``tabletop`` sim, gt segmenter + oracle embedder (SIMULATED features from ground
truth, no model weights), a handful of field iterations. Library checks skip cleanly when trimesh / Open3D are absent.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap import cli  # noqa: E402
from o2vmap.io.export_instances import TOP_LABELS, oriented_box  # noqa: E402
from o2vmap.io.ply import read_ply_header  # noqa: E402
from tiny_run import FRAMES, GT_ORACLE, HEIGHT, TINY_FIELD, WIDTH  # noqa: E402

SETTINGS = [*GT_ORACLE, *TINY_FIELD]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from o2vmap.datasets.sim import make_scene

    scene = make_scene(tmp_path_factory.mktemp("scene") / "tabletop", "tabletop", FRAMES, 0, WIDTH, HEIGHT)
    out = tmp_path_factory.mktemp("runs") / "run"
    args = ["map", str(scene), "--out", str(out), "--quiet", "--preset", "default"]
    args += [a for s in SETTINGS for a in ("--set", s)]
    assert cli.main(args) == 0
    return out, scene


def _ply_body(path: Path) -> np.ndarray:
    """The vertex table of a binary PLY written by o2vmap, read from its header (no library)."""
    header, offset = read_ply_header(path)
    types = {"float": "<f4", "int": "<i4", "uchar": "u1"}
    fields, element = [], None
    for line in header:
        if line.startswith("element "):
            element = line.split()[1]
        elif line.startswith("property ") and element == "vertex":
            fields.append((line.split()[2], types[line.split()[1]]))
    count = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    return np.frombuffer(path.read_bytes()[offset:], dtype=np.dtype(fields), count=count)


def test_mesh_glb_opens_in_trimesh_with_vertex_colors(run: tuple[Path, Path], tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    out, _ = run
    glb, ply = tmp_path / "x.glb", tmp_path / "x.ply"
    assert cli.main(["export", str(out), "--mesh", str(glb)]) == 0
    assert cli.main(["export", str(out), "--mesh", str(ply)]) == 0
    mesh = trimesh.load(glb, force="mesh")
    body = _ply_body(ply)
    assert mesh.visual.kind == "vertex" and len(mesh.vertices) == len(body) > 0 and len(mesh.faces) > 0
    colors = np.asarray(mesh.visual.vertex_colors)
    np.testing.assert_allclose(mesh.vertices, np.stack([body["x"], body["y"], body["z"]], 1), atol=1e-6)
    assert np.array_equal(colors[:, :3], np.stack([body["red"], body["green"], body["blue"]], 1))
    assert colors[:, :3].std() > 0  # real colors, not a constant
    # with a query: the relevance colormap and the relevance itself as a custom attribute
    assert cli.main(["export", str(out), "--mesh", str(glb), "--query", "table"]) == 0
    assert cli.main(["export", str(out), "--mesh", str(ply), "--query", "table"]) == 0
    mesh = trimesh.load(glb, force="mesh", process=False)
    assert "_RELEVANCE" in mesh.vertex_attributes
    np.testing.assert_allclose(np.ravel(mesh.vertex_attributes["_RELEVANCE"]), _ply_body(ply)["relevance"])


def test_points_load_in_open3d_and_trimesh(run: tuple[Path, Path], tmp_path: Path) -> None:
    out, _ = run
    points = tmp_path / "p.ply"
    assert cli.main(["export", str(out), "--points", str(points), "--query", "table"]) == 0
    body = _ply_body(points)
    assert (body["instance"] >= 0).any() and (body["label"] >= 0).any() and body["relevance"].max() > 0.5
    trimesh = pytest.importorskip("trimesh")
    cloud = trimesh.load(points)
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) == len(body)
    raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    for name in ("instance", "label", "label_relevance", "relevance", "observed"):
        assert np.array_equal(np.ravel(raw[name]), body[name]), name


def test_points_load_in_open3d_tensor_reader(run: tuple[Path, Path], tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d", reason="Open3D is optional (the bench extra installs it)")
    out, _ = run
    points = tmp_path / "p.ply"
    assert cli.main(["export", str(out), "--points", str(points), "--query", "table"]) == 0
    body = _ply_body(points)
    cloud = o3d.t.io.read_point_cloud(str(points))
    assert cloud.point.positions.shape[0] == len(body) > 0
    np.testing.assert_allclose(cloud.point.positions.numpy(), np.stack([body["x"], body["y"], body["z"]], 1))
    for name, dtype in (("instance", np.int32), ("label", np.int32), ("relevance", np.float32)):
        values = cloud.point[name].numpy()
        assert values.dtype == dtype and values.shape == (len(body), 1)
        assert np.array_equal(values[:, 0], body[name]), name
    assert np.array_equal(cloud.point["label_relevance"].numpy()[:, 0], body["label_relevance"])
    assert np.array_equal(cloud.point.colors.numpy(), np.stack([body["red"], body["green"], body["blue"]], 1))


def test_instances_have_boxes_and_top_labels(run: tuple[Path, Path], tmp_path: Path) -> None:
    out, scene = run
    inst, points = tmp_path / "i.json", tmp_path / "p.ply"
    assert cli.main(["export", str(out), "--instances", str(inst), "--points", str(points)]) == 0
    listing = json.loads(inst.read_text())
    objects = json.loads((scene / "gt" / "objects.json").read_text())
    classes = sorted({o["class"] for o in objects.values()})
    assert sorted(listing["labels"]) == classes and listing["instances"]
    body = _ply_body(points)
    centers = np.stack([body["x"], body["y"], body["z"]], 1).astype(np.float64)
    named = 0
    for item in listing["instances"]:
        lo, hi = np.array(item["aabb"]["min"]), np.array(item["aabb"]["max"])
        assert np.all(lo <= hi) and item["aabb"]["min"] == item["extent_min"]
        obb = item["obb"]
        rot = np.array(obb["rotation"])
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) > 0
        mine = centers[body["instance"] == item["id"]]
        assert obb["leaves"] == len(mine)
        if len(mine) >= 4:  # every leaf of the instance lies inside its oriented box
            local = (mine - np.array(obb["center"])) @ rot
            assert np.all(np.abs(local) <= np.array(obb["extent"]) / 2 + 1e-6)
        ranks = [lab["relevancy"] for lab in item["labels"]]
        assert ranks == sorted(ranks, reverse=True) and 1 <= len(ranks) <= TOP_LABELS
        assert all(lab["name"] in classes for lab in item["labels"])
        # an instance well inside a ground-truth object's box is labelled with that object's class
        centroid = np.array(item["centroid"])
        holders = [
            o["class"]
            for o in objects.values()
            if np.all(centroid >= np.array(o["aabb_min"]) + 0.01) and np.all(centroid <= np.array(o["aabb_max"]) - 0.01)
        ]
        if len(set(holders)) == 1:
            named += 1
            assert item["labels"][0]["name"] == holders[0], (item["labels"], holders)
    assert named >= 2


def test_oriented_box_of_a_rotated_box() -> None:
    rng = np.random.default_rng(0)
    local = rng.uniform(-1, 1, (500, 3)) * np.array([1.5, 0.6, 0.2])
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1.0]])
    points = local @ rot.T + np.array([3.0, -1.0, 0.5])
    box = oriented_box(points)
    assert box is not None
    np.testing.assert_allclose(sorted(box["extent"], reverse=True), [3.0, 1.2, 0.4], atol=0.05)
    np.testing.assert_allclose(box["center"], [3.0, -1.0, 0.5], atol=0.05)
    assert abs(abs(np.array(box["rotation"])[:, 0] @ rot[:, 0]) - 1) < 1e-3  # longest axis found
    assert oriented_box(points[:3]) is None


def test_bad_export_paths(run: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = run
    assert cli.main(["export", str(out), "--mesh", str(tmp_path / "m.obj")]) == 1
    assert "--mesh: expected a .ply or .glb file" in capsys.readouterr().err
    assert cli.main(["export", str(out), "--points", str(tmp_path / "p.glb")]) == 1
    assert "--points: expected a .ply file" in capsys.readouterr().err
