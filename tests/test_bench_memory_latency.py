"""``o2vmap bench memory`` / ``bench latency``: their argument checks and the field-state breakdown."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.bench.latency import run_latency_bench
from o2vmap.bench.memory import MemoryBenchOptions, field_state_mb, run_memory_bench
from o2vmap.field import FieldConfig, FieldTrainer


def test_bad_counts_and_folders_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--frames"):
        run_memory_bench(MemoryBenchOptions(data=tmp_path, frames=0))
    with pytest.raises(ValueError, match="--data"):
        run_memory_bench(MemoryBenchOptions(data=tmp_path / "nope", frames=3))
    with pytest.raises(ValueError, match="--repeats"):
        run_latency_bench(tmp_path, repeats=0)
    with pytest.raises(ValueError, match="--run"):
        run_latency_bench(tmp_path / "nope")


def test_the_field_state_breakdown_counts_the_compact_keyframes(tmp_path: Path) -> None:
    cfg = FieldConfig(seed=0)
    cfg.sampling.num_rays = 32
    cfg.optim.keyframe_every = 1
    cfg.optim.keyframe_pixels = 1000
    trainer = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    K = np.array([[30.0, 0, 20], [0, 30, 15], [0, 0, 1]])
    for i in range(3):
        pose = np.eye(4)
        pose[0, 3] = 0.02 * i
        rgb = np.full((30, 40, 3), 100 + i, np.uint8)
        trainer.step(SimpleNamespace(rgb=rgb, depth=np.full((30, 40), 1.0, np.float32), pose=pose, K=K), iterations=1)
    path = tmp_path / "field.pt"
    torch.save(trainer.state_dict(), path)
    parts = field_state_mb(path)
    assert parts["keyframe_count"] == 3
    poses_and_k = 3 * (16 + 9) * 8  # float64 pose and K of each keyframe
    assert parts["keyframes"] == pytest.approx((3 * 1000 * 9 + poses_and_k) / 2**20, abs=0.006)
    assert parts["field"] > 0 and parts["optimizer"] > 0
