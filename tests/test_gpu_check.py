"""``scripts/gpu_check.sh``: says clearly when there is no CUDA (no figures), and selects the device by config."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch

from o2vmap.bench.gpu import NO_CUDA_EXIT, paper_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the check measures instead")
def test_without_cuda_the_check_says_so_and_fails() -> None:
    out = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_check.sh")], capture_output=True, text=True)
    assert out.returncode == NO_CUDA_EXIT, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1
    result = json.loads(lines[0])
    assert result["cuda"] is False and "not available" in result["reason"]
    assert not {"fps", "gpu_memory_peak_mb", "seconds"} & set(result)  # no number is made up


@pytest.mark.parametrize("device", ["cuda", "cuda:1", "cpu"])
def test_the_paper_config_puts_every_model_on_the_device(device: str) -> None:
    config, chosen = paper_config(device, None)
    pc = config.perception
    assert config.field.device == device
    assert pc.segmenter == "mobilesam" and pc.segmenters.mobilesam.device == device
    assert pc.segmenters.mobilesam.points_per_side == 32  # the paper's grid
    assert pc.embedder == "clip" and pc.embedders.clip.device == device
    assert "clip ViT-B-16" in chosen["embedder"]
    with_sam, chosen_sam = paper_config(device, "/models/sam_vit_b.pth")
    assert with_sam.perception.segmenter == "sam" and with_sam.perception.segmenters.sam.device == device
    assert "sam_vit_b" in chosen_sam["segmenter"]
    small, _ = paper_config(device, None, ["perception.segmenters.mobilesam.points_per_side=4"])
    assert small.perception.segmenters.mobilesam.points_per_side == 4  # --set comes last
    with pytest.raises(ValueError, match="nope"):
        paper_config(device, None, ["field.nope=1"])
