"""A mapper whose Ray pool started a local cluster leaves no actor, worker or cluster process behind on close().

This module's one local cluster is the one the mapper starts (nothing else in the process is connected to Ray).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray")

import ray_fakes  # noqa: E402
from o2vmap.config import MapperConfig  # noqa: E402
from o2vmap.datasets import load  # noqa: E402
from o2vmap.executors import ray_cluster  # noqa: E402
from o2vmap.mapper import Mapper  # noqa: E402

ray.cloudpickle.register_pickle_by_value(ray_fakes)


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie waiting for its parent counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _config(**ray_settings: Any) -> MapperConfig:
    config = MapperConfig(semantic_every=1)
    config.field.enabled = False
    config.perception.segmenter = "gt"
    config.perception.background = True
    config.perception.max_pending = 2
    config.perception.executor = "ray"
    for key, value in ray_settings.items():
        setattr(config.perception.ray, key, value)
    return config.validate()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_close_stops_the_actors_and_the_local_cluster_it_started(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from o2vmap.datasets.sim import make_scene

    if ray.is_initialized():
        ray.shutdown()
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    frames = list(load(make_scene(tmp_path / "scene", "tabletop", frames=4, width=64, height=48)))
    mapper = Mapper(_config(actors=2), segmenter=ray_fakes.SlowSegmenter(0.0), embedder=ray_fakes.ColorEmbedder())
    for frame in frames:
        mapper.add_frame(frame)
    mapper.flush()
    pool = mapper.perception_executor
    assert pool is not None and pool.connection.started_local and pool.connection.owned
    assert ray.is_initialized() and ray_cluster.users() == 1
    # another pool asking for more than the local cluster has is refused, and leaves the cluster to the first
    other = Mapper(_config(num_cpus=1000.0), segmenter=ray_fakes.SlowSegmenter(0.0), embedder=ray_fakes.ColorEmbedder())
    with pytest.raises(ValueError, match=r"perception.ray.actors, perception.ray.num_cpus: 1 actors x 1000 CPU"):
        other.add_frame(frames[0])
    assert other.frames_added == 0 and ray_cluster.users() == 1 and ray.is_initialized()
    actors = pool.actor_pids()
    node = ray._private.worker._global_node
    cluster = [info.process.pid for infos in node.all_processes.values() for info in infos]
    assert len(actors) == 2 and all(_alive(p) for p in actors + cluster) and len(cluster) >= 3
    assert all(p != os.getpid() for p in actors)
    mapper.close()
    assert mapper.perception_executor is None and not ray.is_initialized() and ray_cluster.users() == 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(p) for p in actors + cluster):
        time.sleep(0.2)
    assert [p for p in actors + cluster if _alive(p)] == []
    assert mapper.summary()["perception"]["completed"] == len(frames)
    other.close()
    assert not ray.is_initialized()
