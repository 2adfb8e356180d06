"""Many scenes: ``o2vmap eval A B --ray`` gives the reports of two serial runs; ``o2vmap map A B`` resumes, skips and
reports a failing scene while the others finish.

The Ray test runs the command as a user would: it starts its own local cluster (the one of this module) and must
leave nothing behind.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import pytest

from o2vmap import cli
from o2vmap.eval.scene_job import read_report, without_timings

EVAL = ["--embedder", "oracle", "--segmenter", "gt"]
MAP = [
    "--preset",
    "default",
    "--set",
    "field.enabled=false",
    "--set",
    "perception.segmenter=gt",
    "--set",
    "perception.embedder=oracle",
    "--set",
    "semantic_every=2",
    "--save-every",
    "3",
    "--quiet",
]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from o2vmap.datasets.sim import make_scene

    root = tmp_path_factory.mktemp("scenes")
    make_scene(root / "tabletop", "tabletop", frames=8, width=80, height=60)
    make_scene(root / "living", "living", frames=8, width=80, height=60, seed=1)
    return root


def test_eval_of_two_scenes_on_ray_gives_the_reports_of_two_serial_runs(
    scenes: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    ray = pytest.importorskip("ray")
    monkeypatch.chdir(scenes)  # relative scene paths: the Ray tasks work in this directory too
    assert not ray.is_initialized()
    for name in ("tabletop", "living"):
        assert cli.main(["eval", name, *EVAL, "--out", f"serial/{name}.json"]) == 0
    capsys.readouterr()
    assert cli.main(["eval", "tabletop", "living", "--ray", *EVAL, "--out", "many"]) == 0
    table = capsys.readouterr().out
    assert "2 scenes: 2 done, 0 skipped" in table and "mIoU full" in table
    assert not ray.is_initialized()  # the local cluster the command started is gone
    for name in ("tabletop", "living"):
        serial = json.loads((scenes / "serial" / f"{name}.json").read_text())
        many = json.loads((scenes / "many" / f"{name}.json").read_text())
        assert many["scene"] == name and many["methods"]["full"]["mean_iou"] > 0.3
        assert without_timings(many) == without_timings(serial)
        assert many["seconds"] != serial["seconds"]  # really two runs
    # a finished scene is not redone: no cluster needed, the reports are untouched
    before = {p.name: p.stat().st_mtime_ns for p in (scenes / "many").iterdir()}
    assert cli.main(["eval", "tabletop", "living", "--ray", *EVAL, "--out", "many"]) == 0
    assert "0 done, 2 skipped" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in (scenes / "many").iterdir()} == before
    # ... unless it was made with other settings: that scene is reported, not skipped or overwritten
    assert cli.main(["eval", "tabletop", "living", *EVAL, "--rule", "threshold", "--out", "many", "--ray"]) == 1
    err = capsys.readouterr().err
    assert err.count("made with other settings (rule: 'classes' there, 'threshold' asked)") == 2
    assert {p.name: p.stat().st_mtime_ns for p in (scenes / "many").iterdir()} == before


def test_map_of_several_datasets_reports_a_failing_one_and_resumes_it(
    scenes: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good, bad = scenes / "tabletop", tmp_path / "living"
    shutil.copytree(scenes / "living", bad)
    image = bad / "rgb" / "000005.png"
    saved = image.read_bytes()
    image.write_bytes(saved[:100])  # frame 5 cannot be read
    out = tmp_path / "runs"
    assert cli.main(["map", str(good), str(bad), "--out", str(out), *MAP]) == 1
    captured = capsys.readouterr()
    assert "1 of 2 scenes failed: living (" in captured.err and "cannot decode image" in captured.err
    assert "1 done, 0 skipped (finished before), 1 failed" in captured.out
    manifest = json.loads((out / "living" / "manifest.json").read_text())
    assert manifest["run"]["position"] == 5 < manifest["run"]["total"] == 8  # the frames before the bad one, saved
    finished = (out / "tabletop" / "manifest.json").stat().st_mtime_ns
    image.write_bytes(saved)
    assert cli.main(["map", str(good), str(bad), "--out", str(out), *MAP]) == 0
    table = capsys.readouterr().out
    assert "1 done, 1 skipped" in table and "8/8" in table
    assert (out / "tabletop" / "manifest.json").stat().st_mtime_ns == finished  # not redone
    manifest = json.loads((out / "living" / "manifest.json").read_text())
    assert manifest["run"]["position"] == manifest["state"]["frames_added"] == 8
    lines = (out / "living" / "log.txt").read_text()
    assert "resume" in lines and lines.count("saved generation") >= 3
    # other settings: refused per dataset, naming the key
    assert cli.main(["map", str(good), str(bad), "--out", str(out), *MAP, "--set", "core.voxel_size=0.2"]) == 1
    assert "finished run made with other settings (core.voxel_size: 0.16 there, 0.2 asked)" in capsys.readouterr().err


def test_a_glob_names_the_scenes_and_each_writes_its_own_output(
    scenes: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "reports"
    pattern = str(scenes / "t*")  # one match, still a many-scene run: DIR/<name>.json
    assert cli.main(["eval", pattern, *EVAL, "--methods", "full", "--out", str(out)]) == 0
    assert read_report(out / "tabletop.json") is not None and not (out / "living.json").exists()
    assert "tabletop" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "{a}", "{b}", *EVAL], "--out: several scenes"),
        (["eval", "{a}", "{root}/nope*", *EVAL, "--out", "{out}"], "matches nothing"),
        (["eval", "{a}", "{root}/missing", *EVAL, "--out", "{out}"], "SCENE_DIR: folder or file not found"),
        (["eval", "{a}", "{copy}", *EVAL, "--out", "{out}"], "have the same folder name 'tabletop'"),
        (["eval", "{a}", "{b}", *EVAL, "--out", "{out}", "--ray-cpus", "-1"], "--ray-cpus: expected a number >= 0"),
        (["map", "{a}", "{b}", "--out", "{out}", "--rerun"], "--rerun / --rerun-save: one dataset at a time"),
        (["map", "{a}", "{b}", "--out", "{out}", "--set", "core.voxel_size=-1"], "core.voxel_size"),
    ],
)
def test_bad_scene_arguments_are_named(
    argv: list[str], message: str, scenes: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "other" / "tabletop"
    copy.mkdir(parents=True)
    values = {"a": scenes / "tabletop", "b": scenes / "living", "root": scenes, "out": tmp_path / "o", "copy": copy}
    assert cli.main([a.format(**values) for a in argv]) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written


def test_a_scene_taken_for_the_ray_address_is_a_scene(scenes: Path) -> None:
    import argparse

    from o2vmap.commands.scenes import scene_arguments

    args = argparse.Namespace(ray=str(scenes / "living"))
    assert scene_arguments([scenes / "tabletop"], args, "SCENE_DIR") == [
        str(scenes / "living"),
        str(scenes / "tabletop"),
    ]
    assert args.ray == ""  # a local cluster


def test_the_scene_jobs_pickle_for_ray_tasks(tmp_path: Path) -> None:
    import argparse
    import functools

    from o2vmap.commands.map import map_scene
    from o2vmap.eval.runner import EvalConfig
    from o2vmap.eval.scene_job import eval_task

    for job in (
        functools.partial(map_scene, argparse.Namespace(out=tmp_path, overrides=["a=1"])),
        functools.partial(eval_task, EvalConfig(frames=slice(0, 4, 2))),
    ):
        again = pickle.loads(pickle.dumps(job))
        assert again.func is job.func and again.args[0] == job.args[0]
