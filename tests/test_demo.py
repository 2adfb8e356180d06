"""``o2vmap demo`` end to end on a tiny scene (gt segmenter + oracle embedder: SIMULATED features, for speed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("pybullet", reason="the demo builds a sim scene (pip install 'o2vmap[sim]')")

from o2vmap.cli import main  # noqa: E402
from o2vmap.commands.arguments import parse_size  # noqa: E402


def test_demo_writes_report_pngs_and_mesh(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--frames", "3", "--size", "48x36", "--segmenter", "gt"]
    args += ["--embedder", "oracle", "--semantic-every", "2", "--render-size", "24x18", "--eval-every", "1"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "mapping frame 3/3" in captured.err and "embedder oracle: " in captured.err  # progress, on stderr
    assert "SIMULATED" in captured.out and "report.md" in captured.out
    report = json.loads((out / "report.json").read_text())
    assert report["rule"]["name"] == "classes" and {"floor", "wall"} <= set(report["rule"]["other_classes"])
    markdown = (out / "report.md").read_text()
    assert "**Embedder: oracle.**" in markdown and "SIMULATED" in markdown and "| mug |" in markdown
    for entry in report["queries"].values():
        image = cv2.imread(str(out / entry["summary_png"]))
        assert image is not None and image.shape[0] >= 240 and image.shape[1] >= 3 * 320  # three panels
        assert entry["summary_png"] in markdown
    assert report["simulated_features"] and "SIMULATED" in report["note"]
    assert report["mapping"]["frames"] == 3 and report["mapping"]["semantic_frames"] == 2 and report["fps"] > 0
    assert set(report["per_query_iou"]) >= {"mug", "teddy bear", "table"}
    assert report["per_query_iou"]["table"] > 0.3
    assert report["instances"] and report["mesh"]["written"] and (out / "mesh.ply").stat().st_size > 0
    for entry in report["queries"].values():
        assert (out / entry["relevance_png"]).is_file()


def test_demo_rejects_bad_sizes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="--size"):
        parse_size("320by240", "--size", minimum=8)
    assert main(["demo", "--out", str(tmp_path), "--size", "4x4"]) == 1
    assert "size" in capsys.readouterr().err


def test_demo_without_clip_weights_fails_at_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--embedder", "clip", "--set", f"perception.embedders.clip.cache_dir={tmp_path}"]
    args += [
        "--set",
        "perception.embedders.clip.model_name=ViT-S-32",
        "--set",
        "perception.embedders.clip.pretrained=x",
    ]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "perception.embedders.clip.download=true" in err and str(tmp_path) in err
    assert not (out / "scene").exists()  # before the scene is rendered
