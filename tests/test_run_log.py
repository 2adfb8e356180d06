"""The run folder's log.txt written by ``o2vmap map``: a line per frame, appended on --resume, warnings, errors."""

from __future__ import annotations

import logging
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from o2vmap.io.run_log import LOG_FILE, frame_line, run_log

FRAME_LINE = re.compile(
    r"INFO o2vmap\.run: frame (\d+) \[(\d+)/(\d+)\]( semantic)? field [\d.]+s .*total [\d.]+s, [\d.]+ fps "
    r"\(avg [\d.]+\), leaves \d+, instances \d+(, (not )?perceived: [a-z_]+ \((novelty [\d.]+|no measured depth)\))?$"
)


def test_frame_line_format() -> None:
    stats = {
        "frame": 12,
        "semantic": True,
        "seconds": {"field": 0.08, "segment": 0.01, "embed": 0.002, "integrate": 0.004, "wait": 0.0, "total": 0.1},
        "leaves": 2319,
        "instances": 7,
    }
    assert frame_line(3, 8, stats, 9.5) == (
        "frame 12 [3/8] semantic field 0.080s segment 0.010s embed 0.002s integrate 0.004s wait 0.000s "
        "total 0.100s, 10.00 fps (avg 9.50), leaves 2319, instances 7"
    )
    plain = frame_line(1, 1, {"frame": 0, "seconds": {"field": 0.5, "total": 0.5}}, 2.0)
    assert plain == "frame 0 [1/1] field 0.500s total 0.500s, 2.00 fps (avg 2.00)"


def test_frame_line_says_when_the_memory_budget_was_met() -> None:
    base = {"frame": 3, "seconds": {"total": 0.5}, "leaves": 300, "instances": 2}
    assert "budget" not in frame_line(4, 9, base, 1.0)
    assert "budget" not in frame_line(4, 9, {**base, "budget_reached": False, "budget_refused_voxels": 0}, 1.0)
    full = frame_line(4, 9, {**base, "budget_reached": True}, 1.0)
    assert full.endswith("budget met (core.max_leaves / max_feature_bytes)")
    refused = frame_line(
        4, 9, {**base, "budget_reached": True, "budget_refused_splits": 7, "budget_refused_voxels": 3}, 1.0
    )
    assert refused.endswith("refused 7 splits, 3 voxels")


def test_mapper_reports_the_leaf_budget_and_a_loaded_map_keeps_it() -> None:
    """``core.max_leaves`` holds on the field's allocation too, the stats say so, and a map rebuilt from state keeps it."""
    from mapper_fakes import FixedSegmenter, TableEmbedder
    from o2vmap.config import MapperConfig
    from o2vmap.datasets import Frame, Intrinsics
    from o2vmap.mapper import Mapper

    config = MapperConfig()
    config.field.enabled = False
    config.core.max_leaves = 300
    config.semantic_every = 1000
    models = {"segmenter": FixedSegmenter(np.ones((1, 48, 64), bool)), "embedder": TableEmbedder(["wall"])}
    mapper = Mapper(config, **models)
    intrinsics = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    reached = []
    for i in range(6):
        pose = np.eye(4)
        pose[0, 3] = 0.5 * i
        depth = np.full((48, 64), 2.0 + 0.3 * i, np.float32)
        stats = mapper.add_frame(Frame(np.zeros((48, 64, 3), np.uint8), depth, pose, intrinsics, i, float(i)))
        assert mapper.map.num_leaves <= 300
        reached.append(stats["budget_reached"])
    assert reached[-1] and not reached[0]
    again = Mapper.from_state(config, mapper.state_dict(), **models)
    assert again.map.budget()["max_leaves"] == 300


def test_run_log_captures_records_warnings_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with run_log(tmp_path) as log:
        log.info("hello")
        logging.getLogger("o2vmap.somewhere").warning("careful")
        logging.getLogger("o2vmap.somewhere").debug("not logged")
        warnings.warn("deprecated thing", UserWarning, stacklevel=1)
    with pytest.raises(RuntimeError), run_log(tmp_path):
        raise RuntimeError("boom")
    text = (tmp_path / LOG_FILE).read_text()
    assert "INFO o2vmap.run: hello" in text and "WARNING o2vmap.somewhere: careful" in text
    assert "not logged" not in text
    assert "WARNING o2vmap.run: UserWarning: deprecated thing" in text
    assert "ERROR o2vmap.run: failed: RuntimeError: boom" in text and "Traceback" in text
    err = capsys.readouterr().err
    assert "careful" in err and "deprecated thing" in err  # stderr: warnings only (the CLI reports errors itself)
    assert "hello" not in err and "boom" not in err
    # handlers are gone afterwards: nothing more reaches the file
    logging.getLogger("o2vmap.run").warning("after")
    assert "after" not in (tmp_path / LOG_FILE).read_text()


def _frame_lines(text: str) -> list[tuple[int, int]]:
    """(frame index, position) of each frame line, in order."""
    out = []
    for line in text.splitlines():
        match = FRAME_LINE.search(line)
        if match:
            out.append((int(match.group(1)), int(match.group(2))))
    return out


def test_map_logs_each_frame_and_appends_on_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
    from o2vmap import cli
    from o2vmap.datasets.sim import make_scene
    from o2vmap.mapper import Mapper
    from test_cli_run import FRAMES, HEIGHT, WIDTH, _map_args

    scene = make_scene(tmp_path / "tabletop", "tabletop", FRAMES, 0, WIDTH, HEIGHT)
    out = tmp_path / "run"
    original = Mapper.add_frame

    def interrupted(self: Mapper, frame: object) -> dict:
        if self.frames_added == 5:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", interrupted)
    assert cli.main(_map_args(scene, out)) == 130
    first = (out / LOG_FILE).read_text()
    assert _frame_lines(first) == [(i, i + 1) for i in range(5)]
    assert "INFO o2vmap.run: start " in first.splitlines()[0]
    assert "WARNING o2vmap.run: interrupted at 5/8 frames" in first
    monkeypatch.setattr(Mapper, "add_frame", original)

    def warn_on_frame_6(self: Mapper, frame: object) -> dict:
        if self.frames_added == 6:
            warnings.warn("frame 6 looks odd", UserWarning, stacklevel=1)
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", warn_on_frame_6)
    assert cli.main(["map", str(scene), "--out", str(out), "--resume", "--quiet"]) == 0
    text = (out / LOG_FILE).read_text()
    assert text.startswith(first)  # appended, not rewritten
    rest = text[len(first) :]
    assert "INFO o2vmap.run: resume " in rest and "at 5/8 frames" in rest
    assert _frame_lines(text) == [(i, i + 1) for i in range(FRAMES)]  # each frame once, in order
    assert "WARNING o2vmap.run: UserWarning: frame 6 looks odd" in rest
    done = rf"INFO o2vmap\.run: done: mapped {FRAMES}/{FRAMES} frames into {re.escape(str(out))}: \d+ leaves"
    assert re.search(done, rest.rstrip().splitlines()[-1])
    assert len(re.findall(r"INFO o2vmap\.run: saved generation \d+", text)) >= 3


def test_map_logs_an_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
    from o2vmap import cli
    from o2vmap.datasets.sim import make_scene
    from o2vmap.mapper import Mapper
    from test_cli_run import HEIGHT, WIDTH, _map_args

    scene = make_scene(tmp_path / "tabletop", "tabletop", 3, 0, WIDTH, HEIGHT)
    original = Mapper.add_frame

    def failing(self: Mapper, frame: object) -> dict:
        if self.frames_added == 2:
            raise RuntimeError("sensor exploded")
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", failing)
    out = tmp_path / "run"
    assert cli.main(_map_args(scene, out)) == 1
    assert "sensor exploded" in capsys.readouterr().err
    text = (out / LOG_FILE).read_text()
    assert _frame_lines(text) == [(0, 1), (1, 2)]
    assert "ERROR o2vmap.run: failed: RuntimeError: sensor exploded" in text and "Traceback" in text
