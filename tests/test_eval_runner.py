"""The evaluation runner on a tiny simulated scene (gt segmenter + SIMULATED oracle features): JSON schema."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

from o2vmap.eval.report import format_table, write_report  # noqa: E402
from o2vmap.eval.runner import EvalConfig, parse_frames, run_eval  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from o2vmap.datasets.sim import make_scene

    return make_scene(tmp_path_factory.mktemp("sim") / "tabletop", "tabletop", frames=6, width=64, height=48)


class _StandInMapper:
    """Not the O2V mapper: a map of the allocated voxels with constant relevance, to test the runner's plumbing."""

    def __init__(self, segmenter: Any, embedder: Any) -> None:
        from o2vmap import _core

        self.voxel_map = _core.VoxelMap(voxel_size=0.16, feature_dim=8)
        self.segmenter, self.embedder, self.frames = segmenter, embedder, 0

    def add_frame(self, frame: Any) -> dict[str, int]:
        from o2vmap.geometry import backproject_depth

        masks = self.segmenter.segment(frame.rgb)
        self.embedder.encode_masks(frame.rgb, masks)
        points, _ = backproject_depth(frame.depth, frame.intrinsics.matrix(), frame.pose)
        self.voxel_map.allocate_points(points)
        self.frames += 1
        return {"frame": self.frames}

    def render_relevance(self, text: str, pose: Any, intrinsics: Any, size: Any = None, depth: Any = None) -> Any:
        return np.full((size[1], size[0]), 0.6 if text == "table" else 0.4, np.float32)

    def voxel_relevance(self, text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        leaves = self.voxel_map.leaf_ids()
        return leaves, np.full(leaves.size, 0.6 if text == "table" else 0.4, np.float32), np.zeros((leaves.size, 3))


def test_parse_frames() -> None:
    assert parse_frames("0:20:2") == slice(0, 20, 2)
    assert parse_frames("::3") == slice(None, None, 3)
    assert parse_frames("5") == slice(5, 6)
    with pytest.raises(ValueError, match="step"):
        parse_frames("0:4:0")
    with pytest.raises(ValueError, match="integers"):
        parse_frames("a:b")


def test_backend_options_follow_the_config() -> None:
    from o2vmap.config import MapperConfig
    from o2vmap.eval.runner import backend_options

    perception = MapperConfig.preset("cpu").perception
    assert backend_options(perception, "segmenter", "mobilesam")["points_per_side"] == 8  # the preset's grid
    assert backend_options(perception, "segmenter", "gt") == {}
    assert backend_options(perception, "segmenter", "mobilesam", {"points_per_side": 4})["points_per_side"] == 4
    assert backend_options(perception, "embedder", "oracle")["label_noise"] == 0.0
    with pytest.raises(ValueError, match="kind"):
        backend_options(perception, "decoder", "oracle")


def test_mapper_config_takes_overrides_and_noise(tmp_path: Path) -> None:
    from o2vmap.eval.runner import mapper_config

    file = tmp_path / "c.json"
    file.write_text(json.dumps({"core": {"split_threshold": 0.7}}))
    config = EvalConfig(
        embedder="oracle",
        segmenter="gt",
        config_file=str(file),
        overrides=("core.max_depth=2", "perception.embedders.oracle.seed=5"),
        label_noise=0.4,
        feature_noise=0.1,
    )
    built = mapper_config(config, "no-split")
    assert built.core.split_threshold == 0.7 and built.core.max_depth == 2 and built.ablation == "no-split"
    oracle = built.perception.embedders.oracle
    assert (oracle.label_noise, oracle.feature_noise, oracle.seed) == (0.4, 0.1, 5)
    assert (built.perception.segmenter, built.perception.embedder) == ("gt", "oracle")
    with pytest.raises(ValueError, match="label_noise"):
        EvalConfig(embedder="oracle", label_noise=1.5)
    with pytest.raises(ValueError, match="oracle"):
        EvalConfig(embedder="conse", label_noise=0.2)
    with pytest.raises(ValueError, match="core.max_depth"):
        mapper_config(EvalConfig(overrides=("core.max_depth=99",)))


def test_config_rejects_unknown_method() -> None:
    with pytest.raises(ValueError, match="methods"):
        EvalConfig(methods=("full", "bogus"))


def test_runner_schema_with_stand_in_mapper(scene: Path, tmp_path: Path) -> None:
    pytest.importorskip("o2vmap._core")
    made: list[_StandInMapper] = []

    def factory(method: str, segmenter: Any, embedder: Any) -> _StandInMapper:
        made.append(_StandInMapper(segmenter, embedder))
        return made[-1]

    config = EvalConfig(embedder="oracle", segmenter="gt", methods=("full", "2d", "no-split"), frames=slice(0, 6, 2))
    report = run_eval(scene, config, mapper_factory=factory)
    assert set(report["methods"]) == {"full", "2d", "no-split"}
    assert report["embedder"] == "oracle" and report["embedder_simulated"] is True
    assert report["segmenter"] == "gt" and report["frames"] == "0:6:2" and report["mapped_frames"] == 3
    assert report["perception_frames"] == 3  # each frame segmented once, shared by all methods
    texts = [q["text"] for q in report["queries"]]
    for entry in report["methods"].values():
        assert set(entry["per_query"]) == set(texts)
        assert entry["mean_iou"] is None or 0.0 <= entry["mean_iou"] <= 1.0
    # the 2d baseline on ground-truth masks with simulated features is near perfect
    assert report["methods"]["2d"]["mean_iou"] > 0.9
    assert report["methods"]["2d"]["miou3d"] is None
    # stand-in: every pixel is "table", every voxel is "table"
    full = report["methods"]["full"]
    assert 0.0 < full["per_query"]["table"] < 1.0 and full["per_query"]["mug"] in (0.0, None)
    assert full["scores3d"]["per_class"]["table"]["acc"] == pytest.approx(1.0)
    assert full["miou3d"] is not None and full["scores3d"]["template"] == "{}"
    path = write_report(report, tmp_path / "r.json")
    loaded = json.loads(path.read_text())
    assert loaded["methods"]["full"]["per_query"].keys() == full["per_query"].keys()
    assert "seconds" in loaded and "mean_iou" in loaded["methods"]["2d"]
    table = format_table(report)
    assert "2d" in table and "SIMULATED" in table


def test_runner_with_real_mapper(scene: Path) -> None:
    pytest.importorskip("o2vmap.mapper")
    config = EvalConfig(
        embedder="oracle", segmenter="gt", methods=("full", "2d", "no-voting", "no-split"), semantic_every=1
    )
    report = run_eval(scene, config)
    for name in ("full", "no-voting", "no-split", "2d"):
        entry = report["methods"][name]
        assert entry["mean_iou"] is not None and 0.0 <= entry["mean_iou"] <= 1.0
    assert report["methods"]["full"]["miou3d"] is not None


def test_cli_eval_writes_report(scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from o2vmap.cli import main

    out = tmp_path / "report.json"
    code = main(
        [
            "eval",
            str(scene),
            "--embedder",
            "oracle",
            "--segmenter",
            "gt",
            "--methods",
            "2d",
            "--frames",
            "0:4:2",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert set(report) >= {"methods", "embedder", "segmenter", "frames", "seconds"}
    assert report["frames"] == "0:4:2" and set(report["methods"]) == {"2d"}
    assert set(report["methods"]["2d"]) >= {"mean_iou", "per_query", "miou3d"}
    assert "mIoU2d" in capsys.readouterr().out


def test_cli_eval_bad_methods_and_missing_gt(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from o2vmap.cli import main

    with pytest.raises(SystemExit):
        main(["eval", str(tmp_path), "--methods", "full,bogus"])
    assert "--methods" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nowhere"), "--methods", "2d"]) == 1


def test_runner_segment_rule_with_real_mapper(scene: Path) -> None:
    pytest.importorskip("o2vmap.mapper")
    config = EvalConfig(methods=("full", "2d"), semantic_every=2, rule="segment", with_3d=False, eval_every=2)
    report = run_eval(scene, config)
    assert report["protocol"]["rule"] == "segment" and report["evaluated_frames"] == 3
    assert report["methods"]["full"]["miou3d"] is None
    assert 0.0 <= report["methods"]["full"]["mean_iou"] <= 1.0


def test_cli_eval_noise_and_settings_are_recorded(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from o2vmap.cli import main

    out = tmp_path / "noisy.json"
    base = ["eval", str(scene), "--embedder", "oracle", "--segmenter", "gt", "--frames", "0:6:2", "--no-3d"]
    args = [*base, "--methods", "full,2d", "--label-noise", "0.4", "--set", "core.split_threshold=0.7"]
    assert main([*args, "--set", "perception.background=false", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    noise = report["perception_noise"]
    assert noise["label_noise"] == 0.4 and noise["feature_noise"] == 0.0 and noise["masks_encoded"] > 0
    assert 0.0 < noise["masks_swapped"] < noise["masks_encoded"]
    protocol = report["protocol"]
    assert protocol["rule"] == "classes" and "none of the queries" in protocol["rule_text"]
    assert {"floor", "wall"} <= set(protocol["other_classes"])  # the room is labelled, no query names it
    assert protocol["overrides"] == ["core.split_threshold=0.7", "perception.background=false"]
    assert main([*base, "--methods", "2d", "--embedder", "conse", "--label-noise", "0.4"]) == 1
    assert "--label-noise" in capsys.readouterr().err
    assert main([*base, "--methods", "2d", "--label-noise", "2"]) == 1
    assert "[0, 1]" in capsys.readouterr().err


def test_leaf_volumes_are_exact_relative_volumes() -> None:
    """A leaf split k times fewer than the finest weighs 8 ** k; sums of them do not depend on the order."""
    from types import SimpleNamespace

    from o2vmap.eval.runner import leaf_volumes

    sizes = np.array([0.16, 0.08, 0.04, 0.16, 0.02], np.float32)  # the core's float32 leaf sizes
    snap = SimpleNamespace(leaf_ids=np.array([7, 3, 11, 5, 2]), sizes=sizes)
    volume_of = leaf_volumes(SimpleNamespace(leaf_snapshot=lambda: snap))
    assert volume_of is not None
    assert volume_of(np.array([7, 3, 11, 5, 2, 99])).tolist() == [512.0, 64.0, 8.0, 512.0, 1.0, 0.0]  # 99: no leaf
    rng = np.random.default_rng(0)
    leaves = rng.choice([7, 3, 11, 5, 2], size=10_000)
    weights = volume_of(leaves)
    assert weights.sum() == weights[rng.permutation(weights.size)].sum() == np.sort(weights).sum()
