from __future__ import annotations

import json

import pytest

from conftest import data_root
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


def test_bench_perception_variants_against_the_baseline(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("onnxruntime")
    root = data_root() / "7scenes-kitchen"
    scene = ["--scene", str(root), "--frames", "300:301"] if root.is_dir() else []  # else the coffee frame
    args = ["bench", "perception", "--json", "--segmenters", "", "--embedders", "", "--variants", "default"]
    assert main([*args, *scene]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    v = out["variants"]
    assert v["frames"] == ([300] if scene else [0]) and v["max_side"] == 320
    assert v["baseline"]["masks_per_frame"] > 0 and v["baseline"]["ms_per_frame"] > 0
    row = v["variants"]["default"]  # the same float model through onnxruntime: the same masks
    assert row["passes"] and row["mean_matched_iou"] >= 0.99 and row["mean_matched_iou_reverse"] >= 0.99
    assert row["speedup"] > 0 and row["cpu_speedup"] > 0 and row["mask_count_ratio"] == pytest.approx(1, abs=0.05)
    assert row["threads"]["encoder"]["backend"] == "onnxruntime" and row["threads"]["encoder"]["intra_op"] == 1
    conse = v["conse"]
    assert conse["masks"] > 0 and conse["onnxruntime"]["max_abs_diff"] < 1e-4
    assert main(["bench", "perception", "--variants", "nope"]) == 1
    assert "unknown variant" in capsys.readouterr().err
