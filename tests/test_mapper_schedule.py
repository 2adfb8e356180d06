"""The mapper's perception schedule: novelty decisions, backpressure replacement, admission, resume, the log line."""

from __future__ import annotations

import base64
import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np
import pytest
import torch

from mapper_fakes import TableEmbedder
from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame, Intrinsics
from o2vmap.io.run_log import frame_line
from o2vmap.mapper import Mapper
from o2vmap.perception.masks import MaskSet
from o2vmap.perception.segmenter import Segmenter

torch.set_num_threads(1)

W, H = 32, 24
K = Intrinsics(W, H, 30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
WALL = 1.0  # meters in front of the camera: the view spans about 1.07 m of the wall


def _frame(index: int, tx: float, depth: float = WALL, tz: float = 0.0) -> Frame:
    """A camera at ``(tx, 0, tz)`` looking down +z at a long wall ``depth`` ahead; the red channel holds the index."""
    pose = np.eye(4)
    pose[0, 3], pose[2, 3] = tx, tz
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = index
    instances = np.ones((H, W), np.int32)
    return Frame(rgb, np.full((H, W), depth, np.float32), pose, K, index, float(index), instances)


class GatedSegmenter(Segmenter):
    """One mask over the whole image; segmenting frame ``i`` (read from the image) waits until ``open(i)``."""

    name = "gated"

    def __init__(self, gated: bool = True) -> None:
        self.mask_set = MaskSet.from_masks(np.ones((1, H, W), bool))
        self.gates: defaultdict[int, threading.Event] = defaultdict(threading.Event)
        self.started: list[int] = []
        self.gated = gated

    def segment(self, rgb: np.ndarray) -> MaskSet:
        index = int(rgb[0, 0, 0])
        self.started.append(index)
        if self.gated and not self.gates[index].wait(timeout=30):
            raise TimeoutError(f"frame {index} was never released")
        return self.mask_set

    def open(self, *indices: int) -> None:
        for i in indices:
            self.gates[i].set()

    def wait_started(self, index: int) -> None:
        deadline = time.monotonic() + 30
        while index not in self.started:
            assert time.monotonic() < deadline, f"frame {index} never started"
            time.sleep(0.005)


def _config(when_busy: str = "replace", background: bool = True, **novelty: Any) -> MapperConfig:
    config = MapperConfig()
    config.field.enabled = False
    pc = config.perception
    pc.min_mask_area = 0.0
    pc.background = background
    pc.max_pending = 1
    pc.schedule = "novelty"
    pc.when_busy = when_busy  # type: ignore[assignment]
    pc.novelty.stride = 2
    pc.novelty.min_gap = novelty.get("min_gap", 1)
    pc.novelty.max_gap = novelty.get("max_gap", 0)
    pc.novelty.threshold = novelty.get("threshold", 0.3)
    config.core.instance_min_points = 5
    return config.validate()


def _mapper(config: MapperConfig, segmenter: Segmenter | None = None) -> Mapper:
    return Mapper(config, segmenter=segmenter or GatedSegmenter(gated=False), embedder=TableEmbedder(["wall"]))


def test_novelty_perceives_new_surface_and_skips_what_was_seen() -> None:
    mapper = _mapper(_config(background=False, min_gap=2, max_gap=6))
    path = [0.0, 0.0, 0.0, 0.0, 1.5, 1.5, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    stats = [mapper.add_frame(_frame(i, tx)) for i, tx in enumerate(path)]
    reasons = [s["perception"] for s in stats]
    assert reasons == [
        "first",  # 0
        "min_gap",  # 1
        "seen",  # 2: the same view
        "seen",  # 3
        "novel",  # 4: a new part of the wall
        "min_gap",  # 5
        "seen",  # 6: what frame 4 saw
        "seen",  # 7: back to the first view
        "seen",  # 8
        "seen",  # 9
        "max_gap",  # 10: six frames after frame 4
        "min_gap",  # 11
        "seen",  # 12
        "seen",  # 13
    ]
    assert [s["semantic"] for s in stats] == [r in ("first", "novel", "max_gap") for r in reasons]
    assert stats[0]["novelty"] == pytest.approx(1.0) and stats[4]["novelty"] > 0.9
    assert stats[2]["novelty"] == 0.0 and stats[7]["novelty"] == 0.0
    assert mapper.semantic_frames == 3
    summary = mapper.summary()["perception"]
    assert summary["decisions"] == {"first": 1, "max_gap": 1, "min_gap": 3, "novel": 1, "seen": 8}
    assert summary["schedule"] == "novelty" and summary["replaced"] == 0


def test_closer_and_squarer_views_count_as_new() -> None:
    mapper = _mapper(_config(background=False, min_gap=1))
    # a wall at z = 3 m, seen from 3 m, then from 1 m, then from 2 m
    assert mapper.add_frame(_frame(0, 0.0, depth=3.0))["perception"] == "first"
    # from 1 m: the view's part of the wall was seen only from about 3 m (> 2 x 1 m)
    closer = mapper.add_frame(_frame(1, 0.0, depth=1.0, tz=2.0))
    assert closer["perception"] == "novel" and closer["novelty"] > 0.9
    # from 2 m: its middle seen from 1 m, its sides from 3 to 3.4 m (<= 2 x 2 m): close enough
    farther = mapper.add_frame(_frame(2, 0.0, depth=2.0, tz=1.0))
    assert farther["perception"] == "seen" and farther["novelty"] < 0.1


def test_every_rule_keeps_its_frames_and_reports_novelty() -> None:
    config = _config(background=False)
    config.perception.schedule = "every"
    config.semantic_every = 3
    mapper = _mapper(config)
    stats = [mapper.add_frame(_frame(i, 0.0)) for i in range(7)]
    assert [s["semantic"] for s in stats] == [i % 3 == 0 for i in range(7)]
    assert [s["perception"] for s in stats][:2] == ["every", "not_every"]
    assert stats[1]["novelty"] == 0.0  # measured for every frame, used only by the novelty rule


def test_a_busy_worker_never_blocks_and_a_newer_frame_replaces_the_waiting_one() -> None:
    segmenter = GatedSegmenter()
    mapper = _mapper(_config(), segmenter)
    try:
        t0 = time.monotonic()
        first = mapper.add_frame(_frame(0, 0.0))
        segmenter.wait_started(0)  # frame 0 is running (held at its gate)
        half = mapper.add_frame(_frame(1, 0.5))  # half new: queued behind frame 0
        assert half["semantic"] and half["perception"] == "novel" and 0.4 < half["novelty"] < 0.7
        assert mapper.pending_frames == [0, 1]
        new = mapper.add_frame(_frame(2, 3.0))  # all new: adds more than frame 1, takes its place
        assert new["semantic"] and new["replaced"] == 1 and mapper.pending_frames == [0, 2]
        again = mapper.add_frame(_frame(3, 0.5))  # adds no more than the waiting frame 2: not perceived
        assert not again["semantic"] and again["perception"] == "busy" and "replaced" not in again
        seen = mapper.add_frame(_frame(4, 0.0))
        assert seen["perception"] == "seen"
        assert time.monotonic() - t0 < 20 and segmenter.started == [0]  # nothing waited for frame 0
        assert first["integrated"] == [] and mapper.semantic_frames == 0
        segmenter.open(0, 2)
        flushed = mapper.flush()
        assert flushed["integrated"] == [0, 2] and mapper.semantic_frames == 2
        assert segmenter.started == [0, 2]  # frame 1 was never perceived, nor integrated
        assert mapper.summary()["perception"]["replaced"] == 1
        line = frame_line(3, 5, new, 1.0)
        assert "perceived: novel (novelty 1.000)" in line and "replaced waiting frame 1" in line
        assert "not perceived: busy" in frame_line(4, 5, again, 1.0)
    finally:
        segmenter.open(*range(10))
        mapper.close()


def test_max_lag_waits_for_perception_only_when_it_trails_too_far() -> None:
    segmenter = GatedSegmenter()
    config = _config()
    config.perception.max_lag = 3
    mapper = _mapper(config.validate(), segmenter)
    try:
        mapper.add_frame(_frame(0, 0.0))
        segmenter.wait_started(0)  # frame 0 is running (held at its gate)
        within = [mapper.add_frame(_frame(i, 0.0)) for i in (1, 2, 3)]  # 1 to 3 frames behind: no wait
        assert all(not s.get("lag_wait") and s["integrated"] == [] for s in within)
        release = threading.Timer(0.3, segmenter.open, args=(0,))
        t0 = time.monotonic()
        release.start()
        behind = mapper.add_frame(_frame(4, 0.0))  # frame 0 would be 4 frames behind: waits for it
        assert time.monotonic() - t0 >= 0.25
        assert behind["lag_wait"] and behind["integrated"] == [0] and mapper.semantic_frames == 1
        summary = mapper.summary()["perception"]
        assert (summary["max_lag"], summary["lag_waits"]) == (3, 1)
    finally:
        segmenter.open(*range(10))
        mapper.close()


def test_wait_mode_waits_and_gives_the_same_map_as_inline_perception() -> None:
    path = [0.0, 0.2, 0.5, 0.9, 1.4, 1.4, 2.0, 0.0]
    results = []
    for background in (False, True):
        mapper = _mapper(_config(when_busy="wait", background=background))
        stats = [mapper.add_frame(_frame(i, tx)) for i, tx in enumerate(path)]
        mapper.close()
        leaf_ids, features, observed = mapper.map.fused_features()
        centers = mapper.map.nodes()[0][leaf_ids]
        order = np.lexsort(centers.T)  # voxel ids may be allocated in another order: compare by position
        results.append(([s["perception"] for s in stats], mapper.semantic_frames, centers[order], features[order]))
    assert results[0][0] == results[1][0] and results[0][1] == results[1][1] >= 3
    np.testing.assert_array_equal(results[0][2], results[1][2])
    np.testing.assert_array_equal(results[0][3], results[1][3])


def test_a_refused_frame_gives_the_replaced_frame_its_place_back(monkeypatch: pytest.MonkeyPatch) -> None:
    segmenter = GatedSegmenter()
    mapper = _mapper(_config(), segmenter)
    try:
        mapper.add_frame(_frame(0, 0.0))
        segmenter.wait_started(0)
        mapper.add_frame(_frame(1, 0.5))
        real = mapper._allocate_from_depth

        def failing(frame: Frame, K: np.ndarray) -> int:
            raise RuntimeError("injected allocation failure")

        monkeypatch.setattr(mapper, "_allocate_from_depth", failing)
        with pytest.raises(RuntimeError, match="injected"):
            mapper.add_frame(_frame(2, 3.0))  # would replace frame 1, but is not admitted
        assert mapper.pending_frames == [0, 1] and mapper.frames_added == 2 and mapper.replaced == 0
        monkeypatch.setattr(mapper, "_allocate_from_depth", real)
        segmenter.open(0, 1)
        assert mapper.flush()["integrated"] == [0, 1]
        assert segmenter.started == [0, 1]
    finally:
        segmenter.open(*range(10))
        mapper.close()


def test_a_resumed_map_knows_what_it_has_seen() -> None:
    config = _config(background=False, min_gap=1)
    mapper = _mapper(config)
    mapper.add_frame(_frame(0, 0.0))
    again = Mapper.from_state(config, mapper.state_dict(), segmenter=GatedSegmenter(False), embedder=mapper.embedder)
    seen = again.add_frame(_frame(1, 0.0))
    assert seen["perception"] == "seen" and seen["novelty"] == 0.0
    new = again.add_frame(_frame(2, 3.0))
    assert new["perception"] == "novel"


def test_schedule_settings_are_checked_and_old_configs_load() -> None:
    with pytest.raises(ValueError, match=r"perception\.novelty\.max_gap: expected 0 or >= min_gap"):
        MapperConfig.from_dict({"perception": {"novelty": {"min_gap": 5, "max_gap": 2}}})
    with pytest.raises(ValueError, match=r"perception\.novelty\.threshold"):
        MapperConfig.from_dict({"perception": {"novelty": {"threshold": 1.5}}})
    with pytest.raises(ValueError, match=r"perception\.schedule: expected one of 'every', 'novelty'"):
        MapperConfig.from_dict({"perception": {"schedule": "sometimes"}})
    with pytest.raises(ValueError, match=r"perception\.when_busy"):
        MapperConfig.from_dict({"perception": {"when_busy": "drop"}})
    old = MapperConfig().to_dict()
    for key in ("schedule", "novelty", "when_busy"):
        del old["perception"][key]  # a run folder's config from before the schedule
    loaded = MapperConfig.from_dict(old)
    assert loaded.perception.schedule == "every" and loaded.perception.when_busy == "wait"
    cpu = MapperConfig.preset("cpu").perception
    assert cpu.schedule == "novelty" and cpu.when_busy == "replace" and cpu.background


def test_a_resumed_run_decides_as_the_uninterrupted_one() -> None:
    config = _config(background=False, min_gap=2, max_gap=5, threshold=0.2)
    path = [0.0, 0.3, 0.6, 0.9, 1.2, 1.2, 1.2, 1.5, 0.0, 0.0, 0.0, 0.0, 2.5, 2.5]
    whole = _mapper(config)
    expected = [whole.add_frame(_frame(i, tx))["perception"] for i, tx in enumerate(path)]
    first = _mapper(config)
    got = [first.add_frame(_frame(i, tx))["perception"] for i, tx in enumerate(path[:7])]
    state = first.state_dict()
    assert state["schedule"]["last_perceived"] is not None
    resumed = Mapper.from_state(config, state, segmenter=GatedSegmenter(False), embedder=first.embedder)
    got += [resumed.add_frame(_frame(i, tx))["perception"] for i, tx in enumerate(path) if i >= 7]
    assert got == expected and len(set(expected)) >= 4


def test_a_malformed_schedule_state_is_refused() -> None:
    from o2vmap.mapper import MapperStateError

    config = _config(background=False)
    mapper = _mapper(config)
    mapper.add_frame(_frame(0, 0.0))
    good = mapper.state_dict()
    sched = good["schedule"]
    distance = np.frombuffer(base64.b64decode(sched["distance"]), "<f4").copy()
    assert np.isfinite(distance).any()

    def encoded(values: np.ndarray) -> str:
        return base64.b64encode(values.astype("<f4").tobytes()).decode()

    nan_distance, high_cosine = distance.copy(), np.zeros_like(distance)
    nan_distance[0], high_cosine[0] = np.nan, 2.0
    bad_values = {
        "expected a dict": [1, 2],
        "last_perceived: expected None or 0 <= n < frames_added": {**sched, "last_perceived": 5},
        "last_perceived: expected None": {**sched, "last_perceived": -1},
        "distance: not base64": {**sched, "distance": "%%%"},
        "cosine: 2 bytes is not a whole number": {**sched, "cosine": "AAA="},
        "cosine: 0 values for": {**sched, "cosine": ""},
        "distance: expected values >= 0": {**sched, "distance": encoded(nan_distance)},
        r"cosine: expected values in \[0, 1\]": {**sched, "cosine": encoded(high_cosine)},
    }
    for case, schedule in bad_values.items():
        with pytest.raises(MapperStateError, match=case) as error:
            Mapper.from_state(
                config, {**good, "schedule": schedule}, segmenter=GatedSegmenter(False), embedder=mapper.embedder
            )
        assert error.value.key == "schedule", case
    # a state from before the schedule (no entry) loads: what it saw comes from the map's observed voxels
    old = {k: v for k, v in good.items() if k != "schedule"}
    again = Mapper.from_state(config, old, segmenter=GatedSegmenter(False), embedder=mapper.embedder)
    seen = again.add_frame(_frame(1, 0.0))
    assert seen["novelty"] == 0.0 and not seen["semantic"]
