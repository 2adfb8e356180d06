"""Perception on a pool of Ray actors: the same map as the thread executor, a killed actor, a frame given up.

One local Ray cluster for the module (started here, so the pools join it and leave it running; the test of a pool
that starts and stops its own cluster is tests/test_ray_shutdown.py).
"""

from __future__ import annotations

import copy
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ray = pytest.importorskip("ray")

import ray_fakes  # noqa: E402  (tests/ helper: pickled by value into the actors)
from o2vmap.config import MapperConfig  # noqa: E402
from o2vmap.datasets import load  # noqa: E402
from o2vmap.executors.ray_pool import RayPerceptionExecutor  # noqa: E402
from o2vmap.mapper import Mapper  # noqa: E402

ray.cloudpickle.register_pickle_by_value(ray_fakes)


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Any:
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Any], dict[int, str]]:
    from o2vmap.datasets.sim import make_scene

    root = make_scene(tmp_path_factory.mktemp("sim") / "tabletop", "tabletop", frames=12, width=96, height=72)
    dataset = load(root)
    classes = {int(i): str(o["class"]) for i, o in dataset.ground_truth.objects.items()}
    return list(dataset), classes


def _config(executor: str, *, pending: int, actors: int = 2, **ray_settings: Any) -> MapperConfig:
    config = MapperConfig(semantic_every=1)
    config.field.enabled = False
    config.perception.segmenter = "gt"
    config.perception.embedder = "oracle"
    config.perception.background = True
    config.perception.max_pending = pending
    config.perception.executor = executor
    config.perception.ray.actors = actors
    for key, value in ray_settings.items():
        setattr(config.perception.ray, key, value)
    return config.validate()


def _embedder() -> ray_fakes.ColorEmbedder:
    return ray_fakes.ColorEmbedder()


def _run(mapper: Mapper, frames: list[Any]) -> list[int]:
    """Map the frames; the frame indices integrated, in the order they were integrated."""
    integrated: list[int] = []
    for frame in frames:
        integrated += mapper.add_frame(frame)["integrated"]
    integrated += mapper.flush()["integrated"]
    return integrated


def _leaves(mapper: Mapper, text: str) -> np.ndarray:
    """Every leaf's center, side and relevancy to ``text``, sorted by position (independent of voxel ids)."""
    ids, relevancy, _ = mapper.voxel_relevance(text)
    snap = mapper.leaf_snapshot()
    by_id = dict(zip(ids.tolist(), relevancy.tolist(), strict=True))
    rows = np.c_[snap.centers, snap.sizes, [by_id[int(i)] for i in snap.leaf_ids]]
    return rows[np.lexsort(rows[:, :4].T)]


def _state(mapper: Mapper) -> tuple[Any, ...]:
    return mapper.instances(), _leaves(mapper, "mug"), _leaves(mapper, "teddy bear"), mapper.semantic_frames


def test_ray_pool_builds_the_thread_executors_map(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    # two actors, up to four frames waiting: frames finish out of order and later than on the thread
    reference = Mapper(_config("thread", pending=4), classes=classes)
    expected_order = _run(reference, frames)
    mapper = Mapper(_config("ray", pending=4), classes=classes)
    assert _run(mapper, frames) == expected_order == [f.index for f in frames]
    pool = mapper.perception_executor
    assert isinstance(pool, RayPerceptionExecutor)
    assert [a["segmenter"] for a in pool.actor_info] == ["gt", "gt"]  # each actor built its own models
    assert len({a["pid"] for a in pool.actor_info} | {os.getpid()}) == 3
    got, want = _state(mapper), _state(reference)
    assert got[0] == want[0] and len(got[0]) > 0  # the same instances: ids, centroids, extents, points, frames
    for a, b in zip(got[1:3], want[1:3], strict=True):
        assert a.shape == b.shape and a.shape[0] > 100
        np.testing.assert_array_equal(a, b)  # the same leaves, with the same relevancy, bit for bit
        assert a[:, 4].max() > 0.5  # the queries find something
    assert got[3] == want[3] == len(frames)
    counters = mapper.perception_counters()
    assert counters["submitted"] == counters["completed"] == len(frames)
    assert counters["retries"] == counters["skipped"] == 0
    mapper.close()
    assert mapper.perception_executor is None and mapper.summary()["perception"]["completed"] == len(frames)
    reference.close()


def test_integrated_at_each_frame_the_map_is_the_same_to_the_byte(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    maps = []
    for executor in ("thread", "ray"):
        config = _config(executor, pending=0, actors=1)  # each frame integrated at the end of its add_frame
        mapper = Mapper(config, segmenter=ray_fakes.SlowSegmenter(0.0), embedder=_embedder())
        _run(mapper, frames)
        maps.append(mapper.map.to_bytes())
        mapper.close()
    assert maps[0] == maps[1]


def test_a_killed_actor_is_replaced_and_every_frame_integrated_once(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    reference = Mapper(_config("thread", pending=8), segmenter=ray_fakes.SlowSegmenter(0.0), embedder=_embedder())
    _run(reference, frames)
    config = _config("ray", pending=8, max_in_flight=4, max_retries=2)
    mapper = Mapper(config, segmenter=ray_fakes.SlowSegmenter(0.3), embedder=_embedder())
    integrated: list[int] = []
    killed = None
    for i, frame in enumerate(frames):
        integrated += mapper.add_frame(frame)["integrated"]
        if i == 4:
            pool = mapper.perception_executor
            assert pool is not None and pool.in_flight >= 2  # both actors are perceiving a frame
            pids = pool.actor_pids()
            killed = pids[0]
            os.kill(killed, signal.SIGKILL)
    integrated += mapper.flush()["integrated"]
    assert integrated == [f.index for f in frames]  # every frame exactly once, in frame order
    counters = mapper.perception_counters()
    assert counters["restarts"] == 1 and counters["retries"] >= 1 and counters["skipped"] == 0
    assert killed not in mapper.perception_executor.actor_pids()
    _same(_state(mapper), _state(reference))
    mapper.close()
    reference.close()


def _same(a: tuple[Any, ...], b: tuple[Any, ...]) -> None:
    assert a[0] == b[0] and a[3] == b[3]
    for x, y in zip(a[1:3], b[1:3], strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_frame_that_kills_every_actor_is_skipped_and_counted(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    frames = [copy.copy(f) for f in frames[:6]]
    poisoned = frames[3]
    poisoned.rgb = poisoned.rgb.copy()
    poisoned.rgb[0, 0] = ray_fakes.POISON
    config = _config("ray", pending=2, max_retries=1)
    mapper = Mapper(config, segmenter=ray_fakes.PoisonSegmenter(), embedder=_embedder())
    integrated: list[int] = []
    skipped: list[int] = []
    for frame in frames:
        stats = mapper.add_frame(frame)
        integrated += stats["integrated"]
        skipped += stats.get("perception_skipped", [])
    stats = mapper.flush()
    integrated += stats["integrated"]
    skipped += stats.get("perception_skipped", [])
    assert skipped == [poisoned.index]
    assert integrated == [f.index for f in frames if f is not poisoned]
    counters = mapper.perception_counters()
    assert counters["skipped"] == 1 and counters["skipped_frames"] == [poisoned.index]
    assert counters["restarts"] == 2 and counters["retries"] == 1  # tried twice (1 + max_retries), two actors died
    assert mapper.semantic_frames == len(frames) - 1 and mapper.frames_added == len(frames)
    mapper.close()


def test_queries_answer_while_frames_are_in_flight(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    config = _config("ray", pending=6, actors=1)
    mapper = Mapper(config, segmenter=ray_fakes.SlowSegmenter(1.5), embedder=_embedder())
    mapper.add_frame(frames[0])
    mapper.flush()
    assert mapper.query("red")  # something to find
    for frame in frames[1:4]:
        mapper.add_frame(frame)
    start = time.perf_counter()
    hits = mapper.query("red", top_k=3)
    seconds = time.perf_counter() - start
    assert hits and seconds < 1.0 and mapper.perception_executor.in_flight >= 2
    mapper.close()


def test_a_model_that_does_not_pickle_is_refused_before_the_frame_is_admitted(
    scene: tuple[list[Any], dict[int, str]],
) -> None:
    frames, classes = scene
    mapper = Mapper(_config("ray", pending=1), classes=classes, segmenter=ray_fakes.LockedSegmenter())
    with pytest.raises(TypeError, match=r"injected segmenter \(LockedSegmenter\) cannot be sent to the Ray actors"):
        mapper.add_frame(frames[0])
    assert mapper.frames_added == 0 and mapper.map.num_base_voxels == 0 and mapper.perception_executor is None
    mapper.close()


def test_backpressure_holds_add_frame_at_max_in_flight(scene: tuple[list[Any], dict[int, str]]) -> None:
    frames, classes = scene
    config = _config("ray", pending=10, actors=1, max_in_flight=2)
    mapper = Mapper(config, segmenter=ray_fakes.SlowSegmenter(0.4), embedder=_embedder())
    mapper.add_frame(frames[0])
    mapper.flush()  # the actor is up
    in_flight, integrated = [], []
    start = time.perf_counter()
    for frame in frames[1:6]:
        integrated += mapper.add_frame(frame)["integrated"]
        in_flight.append(mapper.perception_executor.in_flight)
    seconds = time.perf_counter() - start
    assert max(in_flight) == 2  # never more than max_in_flight
    assert seconds > 3 * 0.4 * 0.9  # add_frame waited for frames to finish instead of queueing five
    assert integrated + mapper.flush()["integrated"] == [f.index for f in frames[1:6]]
    mapper.close()


def test_bad_ray_settings_name_the_key() -> None:
    for key, value, message in (
        ("executor", "dask", "perception.executor"),
        ("ray", {"actors": 0}, "perception.ray.actors"),
        ("ray", {"max_in_flight": 0}, "perception.ray.max_in_flight"),
        ("ray", {"address": ""}, "perception.ray.address"),
        ("ray", {"num_gpus": -1}, "perception.ray.num_gpus"),
    ):
        with pytest.raises(ValueError, match=message):
            MapperConfig.from_dict({"perception": {key: value}})


def test_the_run_folder_keeps_the_executor_setting(tmp_path: Path) -> None:
    from o2vmap.io.run_folder import load_mapper, save_mapper

    mapper = Mapper(_config("ray", pending=1, actors=3), segmenter=ray_fakes.SlowSegmenter(0), embedder=_embedder())
    save_mapper(mapper, tmp_path / "run")
    loaded, _ = load_mapper(tmp_path / "run", segmenter=ray_fakes.SlowSegmenter(0), embedder=_embedder())
    assert loaded.config.perception.executor == "ray" and loaded.config.perception.ray.actors == 3
    assert loaded.query("red") == [] and loaded.perception_executor is None  # a query starts no actor


def test_bench_scale_measures_every_executor_on_the_same_frames(tmp_path: Path) -> None:
    from o2vmap.bench.scale import ScaleOptions, run_scale_bench
    from o2vmap.datasets.sim import make_scene

    data = make_scene(tmp_path / "scene", "tabletop", frames=4, width=64, height=48)
    options = ScaleOptions(
        data=data, frames=2, repeats=1, segmenter="gt", embedder="oracle", scenes=1, scene_frames=3, scene_size=(48, 36)
    )
    options.workdir = tmp_path / "work"
    result = run_scale_bench(options)
    perception = result["perception"]
    for name in ("thread", "ray_1", "ray_2"):
        assert perception[name]["fps"] > 0 and perception[name]["masks_per_frame"] > 0
    assert perception["identical"] is True and perception["frames"] == 2
    assert perception["thread_over_ray_1"] == pytest.approx(perception["thread"]["fps"] / perception["ray_1"]["fps"])
    assert result["scenes"]["reports_identical"] is True, result["scenes"]["reports_differences"]
    assert result["scenes"]["reports_differences"] == [] and result["scenes"]["serial_s"] > 0
    assert result["ray"]["started_local"] is False and ray.is_initialized()  # joined this module's cluster, left it
