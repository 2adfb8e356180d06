"""Ground-truth readers of eval-3d on small files in each dataset's real format (written here with plyfile)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

plyfile = pytest.importorskip("plyfile", reason="the PLY readers need plyfile (pip install 'o2vmap[eval3d]')")

from o2vmap.datasets.gt3d_form import write_labelled_points  # noqa: E402
from o2vmap.eval.eval3d import load_ground_truth  # noqa: E402
from o2vmap.eval.gt3d_replica import vertex_objects  # noqa: E402


def _grid_vertices(n: int) -> np.ndarray:
    return np.stack([np.arange(n, dtype=np.float32), np.zeros(n, np.float32), np.ones(n, np.float32)], axis=1)


def _write_replica(root: Path) -> Path:
    """A Replica-style habitat folder: 8 vertices, 3 quads (object ids per face), an info_semantic.json.

    Quads: 0-1-2-3 object 5 (wall, class 93), 4-5-6-7 object 7 (chair, class 20), 3-4-8-9 object 9 (backpack,
    class 1: not one of the 51). Vertices 3 and 4 belong to two objects (ambiguous). Vertex 10 is in no face.
    """
    habitat = root / "habitat"
    habitat.mkdir(parents=True)
    verts = np.zeros(
        11,
        dtype=[
            ("x", "f4"),
            ("y", "f4"),
            ("z", "f4"),
            ("nx", "f4"),
            ("ny", "f4"),
            ("nz", "f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
    )
    verts["x"] = np.arange(11)
    faces = np.empty(3, dtype=[("vertex_indices", "i4", (4,)), ("object_id", "i4")])
    faces["vertex_indices"] = [[0, 1, 2, 3], [4, 5, 6, 7], [3, 4, 8, 9]]
    faces["object_id"] = [5, 7, 9]
    face_el = plyfile.PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"})
    plyfile.PlyData([plyfile.PlyElement.describe(verts, "vertex"), face_el], text=False).write(
        str(habitat / "mesh_semantic.ply")
    )
    info = {
        "classes": [{"id": 93, "name": "wall"}, {"id": 20, "name": "chair"}, {"id": 1, "name": "backpack"}],
        "objects": [
            {"id": 5, "class_id": 93, "class_name": "wall"},
            {"id": 7, "class_id": 20, "class_name": "chair"},
            {"id": 9, "class_id": 1, "class_name": "backpack"},
        ],
        "id_to_label": [-1, -1, -1, -1, -1, 93, -1, 20, -1, 1],
    }
    (habitat / "info_semantic.json").write_text(json.dumps(info))
    return root


def test_replica_semantic_mesh_reads_into_the_51_classes(tmp_path: Path) -> None:
    root = _write_replica(tmp_path / "office0")
    gt = load_ground_truth("replica", root)
    assert gt.protocol.name == "replica" and gt.vertices.shape == (11, 3)
    np.testing.assert_array_equal(gt.vertices[:, 0], np.arange(11))
    # wall = class 0, chair = class 3; 3 and 4 ambiguous; 8, 9 backpack (not evaluated); 10 in no face
    assert gt.labels.tolist() == [0, 0, 0, -1, -1, 3, 3, 3, -1, -1, -1]
    assert gt.notes["ambiguous_vertices"] == 2
    # the habitat folder and the mesh file itself name the same ground truth
    for other in (root / "habitat", root / "habitat" / "mesh_semantic.ply"):
        assert load_ground_truth("replica", other).labels.tolist() == gt.labels.tolist()


def test_replica_reads_id_to_label_when_objects_are_absent(tmp_path: Path) -> None:
    root = _write_replica(tmp_path / "room0")
    info_path = root / "habitat" / "info_semantic.json"
    info = json.loads(info_path.read_text())
    del info["objects"]
    info_path.write_text(json.dumps(info))
    assert load_ground_truth("replica", root).labels.tolist() == [0, 0, 0, -1, -1, 3, 3, 3, -1, -1, -1]


def test_replica_per_vertex_ids_follow_ovo_semantic_gt_form(tmp_path: Path) -> None:
    mesh = tmp_path / "office0_mesh.ply"
    plyfile.PlyData(
        [plyfile.PlyElement.describe(np.rec.fromarrays(_grid_vertices(4).T, names="x,y,z"), "vertex")]
    ).write(str(mesh))
    labels = tmp_path / "office0.txt"
    labels.write_text("93\n79\n1\n-1\n")
    gt = load_ground_truth("replica", gt_vertices=mesh, gt_labels=labels)
    assert gt.labels.tolist() == [0, 50, -1, -1]
    labels.write_text("93\n79\n")
    with pytest.raises(ValueError, match="2 labels for 4 vertices"):
        load_ground_truth("replica", gt_vertices=mesh, gt_labels=labels)


def test_vertex_objects_marks_shared_vertices_ambiguous() -> None:
    flat = np.array([0, 1, 2, 2, 3, 4])
    face_of = np.array([0, 0, 0, 1, 1, 1])
    out = vertex_objects(6, flat, face_of, np.array([11, 12]))
    assert out.tolist() == [11, 11, -1, 12, 12, -1]


def _write_scannet(folder: Path, nyu40: list[int]) -> Path:
    folder.mkdir(parents=True)
    n = len(nyu40)
    verts = np.zeros(
        n,
        dtype=[
            ("x", "f4"),
            ("y", "f4"),
            ("z", "f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("alpha", "u1"),
            ("label", "u2"),
        ],
    )
    verts["x"] = np.arange(n)
    verts["label"] = nyu40
    faces = np.empty(1, dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = [[0, 1, 2]]
    ply = folder / f"{folder.name}_vh_clean_2.labels.ply"
    plyfile.PlyData(
        [
            plyfile.PlyElement.describe(verts, "vertex"),
            plyfile.PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"}),
        ]
    ).write(str(ply))
    return ply


TSV = (
    "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class\teigen13class\n"
    "1\twall\twall\t8277\t1\t12\twall\twall\twall\n"
    "2\tchair\tchair\t4646\t5\t4\tchair\tchair\tchair\n"
    "40\tpotted plant\tplant\t5\t40\t1\tplant\totherprop\tobjects\n"
    "1191\tmattress\tmattress\t2\t4\t1\tbed\tbed\tbed\n"
    "9000\tsomething rare\tthing\t1\t40\t1\tprop\totherprop\tobjects\n"
)


def test_scannet20_reads_nyu40_labels_of_the_labels_ply(tmp_path: Path) -> None:
    ply = _write_scannet(tmp_path / "scene0011_00", [1, 2, 0, 39, 13, 5])
    for gt_path in (ply.parent, ply):
        gt = load_ground_truth("scannet20", gt_path)
        # wall 0, floor 1, unannotated -1, furniture (39) 19, 13 (not one of the 20) -1, chair (5) 4
        assert gt.labels.tolist() == [0, 1, -1, 19, -1, 4]
        assert gt.protocol.num_classes == 21


def test_scannet200_reads_the_aggregation_through_the_tsv(tmp_path: Path) -> None:
    ply = _write_scannet(tmp_path / "scans" / "scene0050_00", [1, 5, 5, 4, 40, 0])
    scene = ply.parent
    (tmp_path / "scannetv2-labels.combined.tsv").write_text(TSV)  # two folders above the PLY: found
    (scene / "scene0050_00_vh_clean_2.0.010000.segs.json").write_text(
        json.dumps({"sceneId": "scene0050_00", "segIndices": [10, 10, 20, 30, 40, 50]})
    )
    groups = [
        {"id": 0, "objectId": 0, "segments": [10], "label": "wall"},
        {"id": 1, "objectId": 1, "segments": [20], "label": "potted plant"},  # tsv id 40
        {"id": 2, "objectId": 2, "segments": [30], "label": "mattress"},
        {"id": 3, "objectId": 3, "segments": [40], "label": "something rare"},  # id 9000: not one of the 200
        {"id": 4, "objectId": 4, "segments": [50, 99], "label": "not in the tsv"},
    ]
    (scene / "scene0050_00_vh_clean.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    gt = load_ground_truth("scannet200", scene)
    s200 = gt.protocol
    expected = [0, 0, s200.raw_ids.index(40), s200.class_names.index("mattress"), -1, -1]
    assert gt.labels.tolist() == expected
    assert s200.class_names[s200.raw_ids.index(40)] == "plant"  # ScanNet200's name of category id 40
    # a later group overwrites an earlier one (as ScanNet200's preprocessing does)
    groups.append({"id": 5, "objectId": 5, "segments": [10], "label": "chair"})
    (scene / "scene0050_00_vh_clean.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    assert load_ground_truth("scannet200", scene).labels.tolist()[:2] == [1, 1]
    # an explicit --tsv wins; a missing one is named
    with pytest.raises(FileNotFoundError, match="--tsv"):
        load_ground_truth("scannet200", scene, tsv=tmp_path / "nope.tsv")


def test_scannet200_without_the_aggregation_says_what_it_needs(tmp_path: Path) -> None:
    ply = _write_scannet(tmp_path / "scene0231_00", [1, 2, 3])
    (ply.parent / "scannetv2-labels.combined.tsv").write_text(TSV)
    with pytest.raises(FileNotFoundError, match="aggregation"):
        load_ground_truth("scannet200", ply)
    ids = tmp_path / "scene0231_00.txt"  # OVO's scannet200_gt/<scene>.txt form
    ids.write_text("1\n1191\n7\n")
    gt = load_ground_truth("scannet200", ply, gt_labels=ids)
    assert gt.labels.tolist() == [0, 199, gt.protocol.raw_ids.index(7)]


def test_custom_form_round_trips_and_checks_its_input(tmp_path: Path) -> None:
    verts = np.random.default_rng(0).normal(size=(50, 3))
    labels = np.r_[np.arange(50) % 3 - 1]
    paths = write_labelled_points(tmp_path / "gt", verts, labels, ["mug", "teddy bear"])
    gt = load_ground_truth("custom", tmp_path / "gt")
    np.testing.assert_allclose(gt.vertices, verts.astype(np.float32))
    assert gt.labels.tolist() == labels.tolist() and gt.protocol.class_names == ("mug", "teddy bear")
    same = load_ground_truth("custom", gt_vertices=paths[0], gt_labels=paths[1], classes=paths[2])
    assert same.labels.tolist() == gt.labels.tolist()
    # an ASCII PLY with more properties reads the same
    ascii_ply = tmp_path / "ascii.ply"
    table = np.zeros(50, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1")])
    table["x"], table["y"], table["z"] = verts.T
    plyfile.PlyData([plyfile.PlyElement.describe(table, "vertex")], text=True).write(str(ascii_ply))
    np.testing.assert_allclose(load_ground_truth("custom", tmp_path / "gt", gt_vertices=ascii_ply).vertices, verts)
    bad = tmp_path / "bad.txt"
    bad.write_text("0\n" * 49 + "2\n")
    with pytest.raises(ValueError, match=r"bad.txt:50: class index 2 outside \[-1, 2\)"):
        load_ground_truth("custom", tmp_path / "gt", gt_labels=bad)
    bad.write_text("0\n" * 49 + "x\n")
    with pytest.raises(ValueError, match="bad.txt:50: expected one integer"):
        load_ground_truth("custom", tmp_path / "gt", gt_labels=bad)
    bad.write_text("0\n" * 10)
    with pytest.raises(ValueError, match="10 labels for 50 vertices"):
        load_ground_truth("custom", tmp_path / "gt", gt_labels=bad)
    dupes = tmp_path / "classes.txt"
    dupes.write_text("mug\nmug\n")
    with pytest.raises(ValueError, match="--classes.*repeats"):
        load_ground_truth("custom", tmp_path / "gt", classes=dupes)
    not_ply = tmp_path / "v.ply"
    not_ply.write_text("hello\n")
    with pytest.raises(ValueError, match="--gt-vertices.*not a readable PLY"):
        load_ground_truth("custom", tmp_path / "gt", gt_vertices=not_ply)


def test_arguments_that_do_not_fit_the_protocol_are_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--protocol"):
        load_ground_truth("kitti", tmp_path)
    with pytest.raises(ValueError, match="--gt-labels: required for the custom protocol"):
        load_ground_truth("custom", None, gt_vertices=tmp_path / "v.ply")
    with pytest.raises(ValueError, match="--classes: applies to --protocol custom only"):
        load_ground_truth("replica", tmp_path, classes=tmp_path / "c.txt")
    with pytest.raises(ValueError, match="--tsv: applies to --protocol scannet200 only"):
        load_ground_truth("scannet20", tmp_path, tsv=tmp_path / "x.tsv")
    with pytest.raises(ValueError, match="--gt-vertices: required with --gt-labels"):
        load_ground_truth("replica", tmp_path, gt_labels=tmp_path / "l.txt")
    with pytest.raises(FileNotFoundError, match="--gt: no Replica semantic mesh"):
        load_ground_truth("replica", tmp_path)
    with pytest.raises(FileNotFoundError, match="--gt: no ScanNet labelled mesh"):
        load_ground_truth("scannet20", tmp_path)
    with pytest.raises(ValueError, match="--gt: for the custom protocol, expected a folder"):
        load_ground_truth("custom", tmp_path / "missing")
    with pytest.raises(ValueError, match="--gt: required"):
        load_ground_truth("scannet20", None)
