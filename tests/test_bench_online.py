"""``o2vmap bench online``: the ``before`` run is the preset as filed (schedule and pipeline), each run builds its own models."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from o2vmap.bench import online
from o2vmap.bench.online import PREVIOUS_PIPELINE, OnlineBenchOptions, before_pipeline, previous_cpu_config
from o2vmap.config import MapperConfig
from o2vmap.datasets.sim import make_scene

torch.set_num_threads(1)


def test_previous_preset_has_the_previous_schedule_and_pipeline() -> None:
    before, after = previous_cpu_config(), MapperConfig.preset("cpu")
    pb, pa = before.perception, after.perception
    assert (pb.schedule, pb.when_busy, pb.background, pb.max_pending, before.semantic_every) == (
        "every",
        "wait",
        True,
        1,
        10,
    )
    assert pb.segmenters.mobilesam.encoder_backend == "torch"
    assert pb.segmenters.mobilesam.points_per_batch == 64
    assert pb.segmenters.mobilesam.pad_to_square and not pb.segmenters.mobilesam.encoder_int8
    assert pb.embedders.conse.backend == "torch"
    # today's preset is not changed by building the previous one
    assert pa.schedule == "novelty" and pa.segmenters.mobilesam.encoder_backend != "torch"
    assert pa.embedders.conse.backend != "torch"
    report = before_pipeline(before)
    assert report["previous_settings"] == PREVIOUS_PIPELINE
    assert report["schedule"].startswith("every 10th frame")


def test_previous_settings_apply_only_to_the_chosen_backends() -> None:
    config = previous_cpu_config()
    config.perception.segmenter = "gt"
    config.perception.embedder = "oracle"
    assert before_pipeline(config)["previous_settings"] == {}
    config.perception.embedder = "auto"  # auto falls back to conse here
    assert before_pipeline(config)["previous_settings"] == {"conse": PREVIOUS_PIPELINE["conse"]}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_scene(tmp_path_factory.mktemp("bench_online") / "tabletop", "tabletop", frames=6, width=80, height=60)


def test_each_run_builds_its_models_from_its_own_config(scene: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from o2vmap.perception import registry

    built: list[tuple[str, Any]] = []
    real_segmenter, real_embedder = registry.build_segmenter, registry.build_embedder

    def segmenter(name: str, settings: Any = None) -> Any:
        built.append(("segmenter", settings.mobilesam.encoder_backend, settings.mobilesam.points_per_batch))
        return real_segmenter("gt", settings)

    def embedder(name: str, settings: Any = None) -> Any:
        built.append(("embedder", settings.conse.backend))
        return real_embedder("oracle", settings)

    monkeypatch.setattr(registry, "build_segmenter", segmenter)
    monkeypatch.setattr(registry, "build_embedder", embedder)
    after = MapperConfig.preset("cpu")
    after.field.enabled = False  # fast: the schedule and the models are under test, not the field
    monkeypatch.setattr(online, "previous_cpu_config", lambda: _no_field(previous_cpu_config()))
    result = online.run_online_bench(OnlineBenchOptions(scene=scene, eval_every=3, after=after))
    assert built == [
        ("segmenter", "auto", None),
        ("embedder", "auto"),
        ("segmenter", "torch", 64),
        ("embedder", "torch"),
    ]
    assert result["before_pipeline"]["previous_settings"] == PREVIOUS_PIPELINE
    assert result["perceived_before"] == 1  # every 10th of 6 frames: the first
    assert result["perceived_after"] >= 1
    assert set(result["warmup_perception_seconds"]) == {"before", "after"}
    assert result["before"]["models"]["segmenter"] == "gt"
    assert len(result["load_average_1_5_15"]) == 3
    assert 0.0 <= result["mean_iou_before"] <= 1.0


def _no_field(config: MapperConfig) -> MapperConfig:
    config.field.enabled = False
    return config.validate()


@pytest.mark.slow
def test_bench_runs_the_real_models_of_both_presets(scene: Path) -> None:
    """Both presets' MobileSAM + ConSE build and map (the previous pipeline's settings are a valid combination)."""
    result = online.run_online_bench(OnlineBenchOptions(scene=scene, frames=slice(0, 3), eval_every=2))
    before, after = result["before"]["models"], result["after"]["models"]
    assert (before["segmenter_encoder_backend"], before["segmenter_points_per_batch"]) == ("torch", 64)
    assert before["embedder_backend"] == "torch"
    assert after["segmenter_encoder_backend"] == "onnxruntime" and after["embedder_backend"] == "onnxruntime"
    assert result["perceived_before"] == 1 and result["perceived_after"] >= 1
