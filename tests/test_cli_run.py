"""CLI ``map`` -> ``query`` -> ``render`` -> ``export`` on a tiny sim scene; resume; broken run folders; bad args.

The scene: 8 frames at 64x48 of the ``tabletop`` sim; gt segmenter + oracle embedder (SIMULATED features from
ground truth, no model weights); the field runs with a handful of iterations.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap import cli  # noqa: E402
from o2vmap.io.ply import read_ply_header  # noqa: E402
from o2vmap.io.run_folder import read_run_info, read_stats  # noqa: E402

FRAMES, WIDTH, HEIGHT = 8, 64, 48
SETTINGS = [
    "perception.segmenter=gt",
    "perception.embedder=oracle",
    "perception.background=false",
    "perception.min_mask_area=0",
    "core.instance_min_points=5",
    "semantic_every=2",
    "field.sampling.num_rays=256",
    "field.optim.first_frame_iters=30",
    "field.optim.iters_per_frame=2",
    "field.mesh.subdivisions=4",
    "field.render.n_coarse=12",
]


def _map_args(scene: Path, out: Path, *extra: str) -> list[str]:
    args = ["map", str(scene), "--out", str(out), "--quiet", "--save-every", "3"]
    for item in SETTINGS:
        args += ["--set", item]
    return args + list(extra)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from o2vmap.datasets.sim import make_scene

    return make_scene(tmp_path_factory.mktemp("scene") / "tabletop", "tabletop", FRAMES, 0, WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def run_dir(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "full"
    assert cli.main(_map_args(scene, out)) == 0
    return out


def _objects(scene: Path) -> dict[str, dict]:
    return json.loads((scene / "gt" / "objects.json").read_text())


def _visible_class(scene: Path) -> str:
    """The class of the object (not the table, nor the room's floor, walls, ceiling) with the most ground-truth
    pixels over the frames.
    """
    counts: dict[int, int] = {}
    for png in sorted((scene / "gt" / "instances").glob("*.png")):
        ids, n = np.unique(cv2.imread(str(png), cv2.IMREAD_UNCHANGED), return_counts=True)
        for i, c in zip(ids.tolist(), n.tolist(), strict=True):
            counts[i] = counts.get(i, 0) + c
    objects = _objects(scene)
    objects = {i: o for i, o in objects.items() if o["class"] != "table" and o["asset"] != "room"}
    ranked = sorted((n, i) for i, n in counts.items() if str(i) in objects)
    return str(objects[str(ranked[-1][1])]["class"])


def test_map_writes_a_complete_run(run_dir: Path) -> None:
    info = read_run_info(run_dir)
    assert info.frames_added == FRAMES and info.run["position"] == FRAMES
    assert [s["frame"] for s in read_stats(run_dir)] == list(range(FRAMES))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["perception"]["embedder"] == "oracle" and config["field"]["optim"]["iters_per_frame"] == 2
    assert set(info.manifest["files"]) == {"map", "field"}
    # only the latest generation's files remain
    assert sorted(p.name for p in run_dir.glob("map.g*")) == [info.manifest["files"]["map"]]
    assert json.loads((run_dir / "instances.json").read_text())


def test_query_finds_the_object(run_dir: Path, scene: Path, capsys: pytest.CaptureFixture[str]) -> None:
    objects = _objects(scene)
    name = _visible_class(scene)
    capsys.readouterr()
    assert cli.main(["query", str(run_dir), name, "--top-k", "3", "--json"]) == 0
    hits = json.loads(capsys.readouterr().out)
    assert 1 <= len(hits) <= 3 and hits[0]["rank"] == 1
    boxes = [(np.array(o["aabb_min"]), np.array(o["aabb_max"])) for o in objects.values() if o["class"] == name]
    c = np.array(hits[0]["centroid"])
    assert any(np.all(c >= lo - 0.1) and np.all(c <= hi + 0.1) for lo, hi in boxes), (c, boxes)
    assert cli.main(["query", str(run_dir), name]) == 0
    assert "rank" in capsys.readouterr().out


def test_render_color_depth_relevance(run_dir: Path, tmp_path: Path, scene: Path) -> None:
    color, depth, rel = tmp_path / "c.png", tmp_path / "d.png", tmp_path / "r.png"
    assert cli.main(["render", str(run_dir), "--frame", "3", "--out", str(color)]) == 0
    image = cv2.imread(str(color), cv2.IMREAD_UNCHANGED)
    assert image.shape == (HEIGHT, WIDTH, 3) and image.std() > 0
    pose = tmp_path / "pose.txt"
    pose.write_text((scene / "poses.txt").read_text().splitlines()[3])
    assert cli.main(["render", str(run_dir), "--pose", str(pose), "--mode", "depth", "--out", str(depth)]) == 0
    d = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (HEIGHT, WIDTH) and (d > 0).mean() > 0.5
    name = _visible_class(scene)
    args = ["render", str(run_dir), "--frame", "3", "--query", name, "--size", "32x24", "--out", str(rel)]
    assert cli.main(args) == 0
    assert cv2.imread(str(rel)).shape == (24, 32, 3)


def test_export_mesh_points_instances(run_dir: Path, tmp_path: Path, scene: Path) -> None:
    name = _visible_class(scene)
    mesh, points, inst = tmp_path / "m.ply", tmp_path / "p.ply", tmp_path / "i.json"
    args = ["export", str(run_dir), "--mesh", str(mesh), "--query", name, "--instances", str(inst)]
    assert cli.main(args) == 0
    header, _ = read_ply_header(mesh)
    assert "format binary_little_endian 1.0" in header and "property float relevance" in header
    assert any(line.startswith("element face ") and int(line.split()[-1]) > 0 for line in header)
    assert cli.main(["export", str(run_dir), "--points", str(points), "--query", name]) == 0
    header, offset = read_ply_header(points)
    count = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    assert "property int instance" in header and "property uchar red" in header
    dtype = np.dtype(
        [
            ("p", "<f4", 3),
            ("instance", "<i4"),
            ("observed", "u1"),
            ("label", "<i4"),
            ("label_relevance", "<f4"),
            ("rgb", "u1", 3),
            ("relevance", "<f4"),
        ]
    )
    body = np.frombuffer(points.read_bytes()[offset:], dtype=dtype)
    assert body.shape == (count,) and (body["instance"] >= 0).any() and body["relevance"].max() > 0.5
    listed = json.loads(inst.read_text())
    scores = [i["score"] for i in listed["instances"] if i["score"] is not None]
    assert listed["query"] == name and scores == sorted(scores, reverse=True)


def test_leaf_instances_in_chunks_match_the_dense_answer(run_dir: Path) -> None:
    from o2vmap.commands.export import leaf_instances
    from o2vmap.io.run_access import load_run_for_queries

    mapper, _ = load_run_for_queries(run_dir)
    snap = mapper.leaf_snapshot()
    table = mapper.map.instances()
    dense = leaf_instances(mapper, snap.leaf_ids, snap.centers, chunk_elements=snap.leaf_ids.size * len(table["ids"]))
    assert (dense >= 0).sum() > 0
    for chunk in (1, 7 * len(table["ids"]) + 3):  # one leaf at a time; chunks that do not divide the leaves
        assert np.array_equal(leaf_instances(mapper, snap.leaf_ids, snap.centers, chunk_elements=chunk), dense)
    # every assigned instance's (margin-grown) box holds the leaf center
    half = 0.5 * mapper.map.voxel_size
    row = {int(i): k for k, i in enumerate(table["ids"])}
    for leaf in np.flatnonzero(dense >= 0)[:50]:
        k = row[int(dense[leaf])]
        assert np.all(snap.centers[leaf] >= table["extent_min"][k] - half - 1e-6)
        assert np.all(snap.centers[leaf] <= table["extent_max"][k] + half + 1e-6)


def test_export_points_top_label(run_dir: Path, tmp_path: Path, scene: Path) -> None:
    objects = _objects(scene)
    name = _visible_class(scene)
    points = tmp_path / "labels.ply"
    assert cli.main(["export", str(run_dir), "--points", str(points)]) == 0  # default: the run's class list
    header, offset = read_ply_header(points)
    labels = [line.split(" ", 3)[3] for line in header if line.startswith("comment label ")]
    assert name in labels and "table" in labels
    assert "property int label" in header and "property float label_relevance" in header
    dtype = np.dtype(
        [("p", "<f4", 3), ("instance", "<i4"), ("observed", "u1"), ("label", "<i4"), ("label_relevance", "<f4")]
    )
    body = np.frombuffer(points.read_bytes()[offset:], dtype=dtype)
    assert np.array_equal(body["label"] < 0, body["observed"] == 0)  # -1 exactly where never observed
    # the observed leaves inside the object's box are labelled with its class (most of them: boxes are loose)
    box = next(o for o in objects.values() if o["class"] == name)
    inside = np.all((body["p"] >= np.array(box["aabb_min"])) & (body["p"] <= np.array(box["aabb_max"])), axis=1)
    inside &= body["observed"] > 0
    assert inside.any()
    assert np.mean(body["label"][inside] == labels.index(name)) > 0.5
    # an explicit list (names or a file) replaces it; bad lists are refused
    listing = tmp_path / "labels.txt"
    listing.write_text(f"{name}\ntable\n")
    assert cli.main(["export", str(run_dir), "--points", str(points), "--labels", str(listing)]) == 0
    header, _ = read_ply_header(points)
    assert [line for line in header if line.startswith("comment label ")] == [
        f"comment label 0 {name}",
        "comment label 1 table",
    ]
    assert cli.main(["export", str(run_dir), "--points", str(points), "--labels", " , "]) == 1
    assert cli.main(["export", str(run_dir), "--points", str(points), "--labels", "a,b,a"]) == 1


def test_resume_continues_without_repeating(
    scene: Path, run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from o2vmap.mapper import Mapper

    original = Mapper.add_frame

    def interrupted(self: Mapper, frame: object) -> dict:
        if self.frames_added == 5:
            raise KeyboardInterrupt
        return original(self, frame)

    out = tmp_path / "resumed"
    monkeypatch.setattr(Mapper, "add_frame", interrupted)
    assert cli.main(_map_args(scene, out)) == 130
    assert read_run_info(out).frames_added == 5
    monkeypatch.setattr(Mapper, "add_frame", original)
    assert cli.main(["map", str(scene), "--out", str(out), "--resume", "--quiet"]) == 0
    stats = read_stats(out)
    assert [s["frame"] for s in stats] == list(range(FRAMES))  # each frame once, in order
    assert read_run_info(out).frames_added == FRAMES
    # the core map (geometry, queues, instances) equals the uninterrupted run's
    full = json.loads((run_dir / "instances.json").read_text())
    assert json.loads((out / "instances.json").read_text()) == full


def test_crash_during_save_keeps_the_previous_run(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from o2vmap.io import run_folder

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    mapper, _ = run_folder.load_mapper(copy)
    before = read_run_info(copy).generation
    real = run_folder.atomic_write_json

    def failing(path: Path, value: object) -> Path:
        if Path(path).name == "manifest.json":
            raise OSError("disk full (simulated)")
        return real(path, value)

    monkeypatch.setattr(run_folder, "atomic_write_json", failing)
    with pytest.raises(OSError):
        run_folder.save_mapper(mapper, copy)
    monkeypatch.setattr(run_folder, "atomic_write_json", real)
    assert read_run_info(copy).generation == before
    assert run_folder.load_mapper(copy)[0].frames_added == FRAMES


def _broken(run_dir: Path, tmp_path: Path) -> tuple[Path, dict]:
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    return copy, json.loads((copy / "manifest.json").read_text())


def test_truncated_map_gives_a_clear_error(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy, manifest = _broken(run_dir, tmp_path)
    map_file = copy / manifest["files"]["map"]
    map_file.write_bytes(map_file.read_bytes()[:100])
    assert cli.main(["query", str(copy), "mug"]) == 1
    err = capsys.readouterr().err
    assert manifest["files"]["map"] in err and "truncated or corrupted" in err
    # without the manifest's checksum the core's own format check still names the file
    del manifest["sha256"]["map"]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert cli.main(["query", str(copy), "mug"]) == 1
    err = capsys.readouterr().err
    assert "cannot load the map" in err and manifest["files"]["map"] in err


def test_other_version_or_missing_files(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy, manifest = _broken(run_dir, tmp_path)
    (copy / manifest["files"]["field"]).unlink()
    assert cli.main(["query", str(copy), "mug"]) == 1
    assert "missing" in capsys.readouterr().err
    manifest["version"] = 99
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert cli.main(["export", str(copy), "--instances", str(tmp_path / "i.json")]) == 1
    assert "version 99" in capsys.readouterr().err
    (copy / "manifest.json").unlink()
    assert cli.main(["render", str(copy), "--frame", "0", "--out", str(tmp_path / "x.png")]) == 1
    assert "manifest.json" in capsys.readouterr().err


def test_bad_arguments_exit_nonzero(
    scene: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "x")
    assert cli.main(["map", str(scene), "--out", out, "--set", "field.optim.nope=1"]) == 1
    assert "field.optim.nope" in capsys.readouterr().err
    assert cli.main(["map", str(scene), "--out", out, "--set", "semantic_every"]) == 1
    assert "key=value" in capsys.readouterr().err
    assert cli.main(["map", str(scene), "--out", out, "--frames", "a:b"]) == 1
    assert "--frames" in capsys.readouterr().err
    assert cli.main(["map", str(tmp_path / "nowhere"), "--out", out]) == 1
    assert "DATASET" in capsys.readouterr().err
    assert cli.main(["map", str(scene), "--out", str(run_dir)]) == 1
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["query", str(tmp_path / "nothing"), "mug"]) == 1
    assert "run folder not found" in capsys.readouterr().err
    assert cli.main(["query", str(run_dir), "mug", "--top-k", "0"]) == 1
    assert "--top-k" in capsys.readouterr().err
    assert cli.main(["render", str(run_dir), "--frame", "99", "--out", str(tmp_path / "a.png")]) == 1
    assert "--frame" in capsys.readouterr().err
    assert cli.main(["export", str(run_dir), "--mesh", str(tmp_path / "m.obj")]) == 1
    assert "--mesh" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse: --frame or --pose is required
        cli.main(["render", str(run_dir), "--out", str(tmp_path / "a.png")])
    assert exc.value.code == 2


def test_config_file_and_overrides(tmp_path: Path) -> None:
    from o2vmap.io.config_file import build_config

    toml = tmp_path / "c.toml"
    toml.write_text('semantic_every = 3\n[field.optim]\niters_per_frame = 5\n[perception]\nsegmenter = "gt"\n')
    config = build_config("cpu", toml, ["field.optim.iters_per_frame=7", "query.segment_rule=both"])
    assert config.semantic_every == 3 and config.perception.segmenter == "gt"
    assert config.field.optim.iters_per_frame == 7 and config.query.segment_rule == "both"
    bad = tmp_path / "bad.json"
    bad.write_text('{"field": {"optim": {"itres_per_frame": 1}}}')
    with pytest.raises(ValueError, match="field.optim.itres_per_frame"):
        build_config(None, bad)
    with pytest.raises(ValueError, match="ablation"):
        build_config(None, None, ["ablation=nope"])


@pytest.mark.parametrize("fault", ["truncated color", "depth of another size"])
def test_a_dataset_error_saves_the_frames_before_it(
    fault: str, scene: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "scene"
    shutil.copytree(scene, broken)
    if fault == "truncated color":
        bad = broken / "rgb" / "000005.png"
        bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    else:
        bad = broken / "depth" / "000005.png"
        cv2.imwrite(str(bad), np.zeros((HEIGHT // 2, WIDTH // 2), np.uint16))
    out = tmp_path / "run"
    capsys.readouterr()
    assert cli.main(_map_args(broken, out, "--save-every", "0")) == 1
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("o2vmap: error:")]
    assert len(errors) == 1 and str(bad) in errors[0] and "Traceback" not in err, err
    # the five frames before the bad one were saved (with --save-every 0 nothing else would have been)
    info = read_run_info(out)
    assert info.frames_added == 5 and info.run["position"] == 5
    assert [s["frame"] for s in read_stats(out)] == list(range(5))
    assert "could not save" not in (out / "log.txt").read_text()
    # once the file is repaired, --resume maps the rest: the same map as the uninterrupted run
    shutil.copy(scene / bad.relative_to(broken), bad)
    assert cli.main(["map", str(broken), "--out", str(out), "--resume", "--quiet"]) == 0
    assert read_run_info(out).frames_added == FRAMES
    assert json.loads((out / "instances.json").read_text()) == json.loads((run_dir / "instances.json").read_text())


def test_a_save_past_the_file_size_limit_names_the_file(scene: Path, tmp_path: Path) -> None:
    """As on a full disk: the map file cannot be written ("File too large"); one error line names it, exit 1."""
    import os
    import subprocess
    import sys

    out = tmp_path / "run"
    code = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (32768, 32768))\n"
        "from o2vmap import cli\n"
        f"sys.exit(cli.main({_map_args(scene, out)!r}))\n"
    )
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    errors = [line for line in done.stderr.splitlines() if line.startswith("o2vmap: error:")]
    assert done.returncode == 1 and len(errors) == 1 and "Traceback" not in done.stderr, done.stderr
    assert "File too large" in errors[0] and f"{out}/map.g000001.o2vmap" in errors[0], errors
    assert not list(out.glob(".*.tmp")) and not (out / "manifest.json").exists()


def test_map_takes_backends_and_oracle_noise(scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "noisy"
    settings = ["perception.background=false", "field.enabled=false", "semantic_every=2"]
    args = ["map", str(scene), "--out", str(out), "--quiet", "--frames", "0:4"]
    args += [a for s in settings for a in ("--set", s)]
    assert cli.main([*args, "--segmenter", "gt", "--embedder", "oracle", "--label-noise", "0.3"]) == 0
    perception = read_run_info(out).manifest["config"]["perception"]
    assert (perception["segmenter"], perception["embedder"]) == ("gt", "oracle")
    assert perception["embedders"]["oracle"]["label_noise"] == 0.3
    assert perception["embedders"]["oracle"]["feature_noise"] == 0.0
    capsys.readouterr()
    # the noise is the oracle's; gt backends need ground truth
    assert cli.main([*args[:3], str(tmp_path / "a"), "--embedder", "conse", "--label-noise", "0.3"]) == 1
    assert "--label-noise" in capsys.readouterr().err
    assert cli.main([*args[:3], str(tmp_path / "b"), "--embedder", "oracle", "--feature-noise", "-1"]) == 1
    assert "--feature-noise" in capsys.readouterr().err
    bare = tmp_path / "bare"
    shutil.copytree(scene, bare, ignore=shutil.ignore_patterns("gt"))
    assert cli.main(["map", str(bare), "--out", str(tmp_path / "c"), "--segmenter", "gt"]) == 1
    err = capsys.readouterr().err
    assert "--segmenter gt" in err and "ground-truth" in err and not (tmp_path / "c").exists()
    assert cli.main(["map", str(scene), "--out", str(out), "--resume", "--label-noise", "0.1"]) == 1
    assert "--resume" in capsys.readouterr().err
