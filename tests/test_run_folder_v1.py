"""A run folder written before the mapper owned its state (format version 1, main at 5785c29) still loads.

It answers the queries recorded with the code that wrote it with the same top instance, its field is the saved one,
and saving it again with this code writes the same format, which loads to the same answers.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from o2vmap.io.run_access import load_run_for_queries
from o2vmap.io.run_folder import RUN_FORMAT_VERSION, load_mapper, read_run_info, save_mapper

DATA = Path(__file__).parent / "data"
RUN = DATA / "run_v1"
EXPECTED = json.loads((DATA / "run_v1_expected.json").read_text())
TIE = 1e-5
"""Scores within this of the top score are ties: any of them may come first."""


def _check_answers(mapper: object) -> None:
    assert mapper.frames_added == EXPECTED["frames_added"]
    assert int(mapper.map.num_leaves) == EXPECTED["leaves"]
    assert int(mapper.map.num_instances) == EXPECTED["instances"]
    for text, recorded in EXPECTED["queries"].items():
        hits = mapper.query(text, top_k=3)
        tied = {r["id"] for r in recorded if r["score"] >= recorded[0]["score"] - TIE}
        assert hits[0].id in tied, (text, hits[0].id, tied)
        assert hits[0].score == pytest.approx(recorded[0]["score"], abs=1e-4), text
        assert [h.score for h in hits] == pytest.approx([r["score"] for r in recorded], abs=1e-4), text


def test_the_fixture_is_a_version_1_folder_with_clear_winners() -> None:
    info = read_run_info(RUN)
    assert info.manifest["version"] == 1 == RUN_FORMAT_VERSION and info.generation == 2
    assert set(info.manifest["files"]) == {"map", "field"}
    # most recorded queries have one clear top instance, so the test can tell a changed answer
    clear = [q for q in EXPECTED["queries"].values() if q[0]["score"] - q[1]["score"] > 0.01]
    assert len(clear) >= 4


def test_an_old_run_folder_answers_the_recorded_queries() -> None:
    mapper, info = load_run_for_queries(RUN)
    _check_answers(mapper)
    assert info.frames_added == EXPECTED["frames_added"]
    # the field is the one saved: every tensor of its state as in the file
    saved = torch.load(RUN / info.manifest["files"]["field"], weights_only=True)
    for name, tensor in mapper.trainer.field.state_dict().items():
        assert torch.equal(tensor, saved["field"][name]), name
    assert mapper.trainer.frames_seen == saved["frames_seen"] == EXPECTED["frames_added"]
    assert [len(mapper.trainer.keyframes)] == [len(saved["keyframes"])] == [1]
    keyframe, stored = mapper.trainer.keyframes[0], saved["keyframes"][0]
    for name in ("pose", "K"):
        assert torch.equal(torch.from_numpy(keyframe.pose if name == "pose" else keyframe.K), stored[name]), name
    # the float keyframe of the old folder is held compactly now: every pixel is kept and decodes to the saved
    # floats (coordinates and uint8 colors exactly, depth to half a quantisation step)
    assert keyframe.count == stored["depth"].shape[0]
    u, v, depth, _, rgb = keyframe.pixels(np.arange(keyframe.count))
    assert np.array_equal(u, stored["u"].numpy()) and np.array_equal(v, stored["v"].numpy())
    assert np.array_equal(rgb, stored["rgb"].numpy())
    assert np.abs(depth - stored["depth"].numpy()).max() <= keyframe.depth_step / 2 + 1e-6
    assert keyframe.measured == (None if stored["measured"] < 0 else stored["measured"])


def test_an_old_run_folder_saved_again_keeps_its_format_and_answers(tmp_path: Path) -> None:
    copy = tmp_path / "run"
    shutil.copytree(RUN, copy)
    mapper, info = load_mapper(copy)
    again = save_mapper(mapper, copy)
    assert again.generation == info.generation + 1 and again.manifest["version"] == info.manifest["version"]
    assert set(again.manifest) == set(info.manifest) and set(again.manifest["files"]) == {"map", "field"}
    for key in ("frames_added", "semantic_frames"):
        assert again.manifest["state"][key] == info.manifest["state"][key], key
    assert sorted(p.name for p in copy.glob("*.g*")) == sorted(again.manifest["files"].values())
    _check_answers(load_run_for_queries(copy)[0])
