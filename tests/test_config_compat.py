"""Run folders written before the typed backend settings keep loading and answer queries the same.

``tests/data/mapper_config_before_typed_backends.json`` holds ``MapperConfig.to_dict()`` as the code before this
change wrote it (``perception.segmenter_options`` / ``embedder_options`` dicts), among them the manifest config of
a run mapped with :data:`RUN_SETTINGS`. Here the same run is mapped with today's code, its manifest's config is
replaced by that older dict, and the folder must load and give the same instances and scores.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap import cli  # noqa: E402
from o2vmap.config import MapperConfig  # noqa: E402
from o2vmap.io.run_folder import read_run_info  # noqa: E402

OLD = json.loads((Path(__file__).parent / "data" / "mapper_config_before_typed_backends.json").read_text())
RUN_SETTINGS = [
    "perception.segmenter=gt",
    "perception.embedder=oracle",
    "perception.background=false",
    "perception.min_mask_area=0",
    "core.instance_min_points=5",
    "semantic_every=2",
    "field.enabled=false",
    "perception.schedule=every",  # the older run's schedule (today's cpu preset: the novelty rule, never waiting)
    "perception.when_busy=wait",
    "core.max_depth=1",  # the split defaults when the older manifest was written
    "core.split_min_pixels=4",
]
"""The ``--set`` list of the run whose older manifest config is in the data file (``run_manifest``)."""


def _used(config: MapperConfig) -> dict:
    """The settings that take effect: everything but the settings of the backends not chosen."""
    out = config.to_dict()
    p = out["perception"]
    p["segmenters"] = config.perception.segmenter_kwargs()
    p["embedders"] = config.perception.embedder_kwargs()
    return out


def test_old_manifest_config_loads_and_answers_the_same(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from o2vmap.datasets.sim import make_scene

    scene = make_scene(tmp_path / "scene", "tabletop", 6, 0, 64, 48)
    run = tmp_path / "run"
    args = ["map", str(scene), "--out", str(run), "--quiet"]
    for item in RUN_SETTINGS:
        args += ["--set", item]
    assert cli.main(args) == 0
    old_config = OLD["run_manifest"]
    assert "segmenter_options" in old_config["perception"]
    new_config = read_run_info(run).manifest["config"]
    assert _used(MapperConfig.from_dict(old_config)) == _used(MapperConfig.from_dict(new_config))

    old_run = tmp_path / "old_run"
    shutil.copytree(run, old_run)
    manifest = json.loads((old_run / "manifest.json").read_text())
    manifest["config"] = old_config
    (old_run / "manifest.json").write_text(json.dumps(manifest))
    (old_run / "config.json").write_text(json.dumps(old_config))
    capsys.readouterr()
    answers = []
    for folder in (run, old_run):
        assert cli.main(["query", str(folder), "mug", "--json", "--top-k", "3"]) == 0
        answers.append(json.loads(capsys.readouterr().out))
    assert answers[0] and answers[0] == answers[1]
