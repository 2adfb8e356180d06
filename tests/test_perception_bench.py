from __future__ import annotations

import json

import pytest

from o2vmap.cli import main


def test_bench_perception_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    # the cheap backends only, on a small frame: checks the command and its JSON, not the timings
    code = main(
        [
            "bench",
            "perception",
            "--json",
            "--segmenters",
            "felzenszwalb",
            "--embedders",
            "conse",
            "--width",
            "160",
            "--height",
            "120",
            "--repeats",
            "1",
            "--masks",
            "2",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) == {"segmenters", "embedders"}
    row = out["segmenters"]["felzenszwalb"]
    assert row["ms_per_frame"] > 0 and row["masks_per_frame"] >= 1
    assert out["embedders"]["conse"]["ms_per_mask"] > 0


def test_bench_rejects_unknown_backend(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "perception", "--segmenters", "nope"]) == 1
    assert "unknown segmenter" in capsys.readouterr().err
