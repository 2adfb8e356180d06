"""The GPU check (``scripts/gpu_check.sh``): the ``paper`` preset end to end on CUDA, one JSON line.

Maps ``--frames`` frames (default 30) with :meth:`MapperConfig.preset("paper") <o2vmap.config.MapperConfig.preset>`
on ``--device`` (default ``cuda``): the field on that device, SAM when ``--sam-checkpoint`` is given, else MobileSAM
(its packaged weights), and CLIP ViT-B-16 with local weights when found, else with random weights (said in the
output: its timing is real, its features are not). Frames: the 7-Scenes kitchen under ``$O2V_DATA`` when present,
else the built-in ``tabletop`` simulator (pybullet) at 640x480.

The JSON line holds ``cuda`` (whether CUDA ran), ``device`` (the GPU's name), ``fps`` (mapped frames per second,
perception included) and ``fps_after_first`` (without the first frame's warm-up), ``seconds`` per stage summed
over the run (``field``, ``segment``, ``embed``, ``integrate``, ``wait``, ``total``) and ``ms_per_frame`` of each,
``gpu_memory_peak_mb`` (``torch.cuda.max_memory_allocated``) and ``gpu_memory_reserved_peak_mb``, the
``devices`` each part ran on, the models and weights, the frames' source and size.

``--set KEY=VALUE`` changes a setting after all that (e.g. a smaller point grid for a quick run).

Without CUDA it prints ``{"cuda": false, "reason": ...}`` and exits with 2: no number is made up. ``--device
cpu`` runs the same path on the CPU as a plumbing check (``"cuda": false, "plumbing_only": true``; its timings are
the CPU's, not a GPU's).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

NO_CUDA_EXIT = 2
"""Exit status when CUDA was asked for and is not available."""


def _frames(count: int) -> tuple[list[Any], str]:
    data = Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    if data.is_dir():
        from o2vmap.datasets import load

        dataset = load(data)
        return [dataset[i] for i in range(min(count, len(dataset)))], f"7-Scenes kitchen ({data})"
    from o2vmap.datasets.sim import Simulator

    with Simulator("tabletop", 0, 640, 480) as sim:
        return list(sim.frames(count)), "sim tabletop (pybullet)"


def paper_config(device: str, sam_checkpoint: str | None, overrides: Sequence[str] = ()) -> tuple[Any, dict[str, str]]:
    """The ``paper`` preset on ``device``, with the models this machine has, then ``overrides``; what was chosen.

    Args:
        device: Torch device of the field and every model.
        sam_checkpoint: A SAM checkpoint (None: MobileSAM with the paper's 32 x 32 point grid).
        overrides: ``--set`` strings applied last (dotted from the MapperConfig root).
    """
    from o2vmap.config import MapperConfig
    from o2vmap.io.config_file import build_config
    from o2vmap.perception.clip import find_local_clip_weights

    preset = MapperConfig.preset("paper")
    changes = [f"field.device={device}", "perception.embedder=clip", f"perception.embedders.clip.device={device}"]
    chosen: dict[str, str] = {}
    if sam_checkpoint:
        changes += ["perception.segmenter=sam", f"perception.segmenters.sam.device={device}"]
        changes.append(f"perception.segmenters.sam.checkpoint={sam_checkpoint}")
    else:
        grid = preset.perception.segmenters.sam.points_per_side
        changes += ["perception.segmenter=mobilesam", f"perception.segmenters.mobilesam.device={device}"]
        changes.append(f"perception.segmenters.mobilesam.points_per_side={grid}")
    found = find_local_clip_weights(preset.perception.embedders.clip)
    if found is None:
        changes.append("perception.embedders.clip.allow_random_weights=true")
    config = build_config("paper", None, [*changes, *overrides])
    pc = config.perception
    if pc.segmenter == "sam":
        chosen["segmenter"] = f"sam ({pc.segmenters.sam.checkpoint})"
    else:
        chosen["segmenter"] = f"{pc.segmenter} ({pc.segmenter_config().points_per_side} points a side)"
    clip = pc.embedders.clip
    weights = f"({found})" if found is not None else "(RANDOM weights: timing only, features meaningless)"
    chosen["embedder"] = f"{pc.embedder} {clip.model_name} {weights}" if pc.embedder == "clip" else pc.embedder
    return config, chosen


def run_gpu_check(
    frames: int = 30, device: str = "cuda", sam_checkpoint: str | None = None, overrides: Sequence[str] = ()
) -> tuple[dict, int]:
    """Map and measure; the JSON-able result and the exit status (see the module docstring)."""
    import torch

    if frames < 2:
        raise ValueError(f"--frames: expected >= 2, got {frames}")
    on_cuda = device.startswith("cuda")
    if on_cuda and not torch.cuda.is_available():
        return {
            "cuda": False,
            "reason": "CUDA is not available on this machine: no GPU figures were measured",
            "torch": torch.__version__,
            "torch_cuda_build": torch.version.cuda,
        }, NO_CUDA_EXIT
    from o2vmap.mapper import Mapper

    config, chosen = paper_config(device, sam_checkpoint, overrides)
    sequence, source = _frames(frames)
    if on_cuda:
        torch.cuda.reset_peak_memory_stats()
    mapper = Mapper(config, classes={})
    start = time.perf_counter()
    first_done = None
    for frame in sequence:
        mapper.add_frame(frame)
        if first_done is None:
            mapper.flush()
            first_done = time.perf_counter()
    mapper.close()
    if on_cuda:
        torch.cuda.synchronize()
    wall = time.perf_counter() - start
    totals = {k: round(v, 3) for k, v in mapper.totals.items()}
    n = len(sequence)
    result: dict[str, Any] = {
        "cuda": on_cuda,
        "device": torch.cuda.get_device_name(torch.device(device)) if on_cuda else "cpu",
        "frames": n,
        "frames_source": source,
        "size": [int(sequence[0].rgb.shape[1]), int(sequence[0].rgb.shape[0])],
        "fps": round(n / wall, 3),
        "fps_after_first": round((n - 1) / (time.perf_counter() - first_done), 3) if first_done else None,
        "semantic_frames": mapper.semantic_frames,
        "seconds": totals,
        "ms_per_frame": {k: round(1000 * v / n, 1) for k, v in totals.items()},
        "gpu_memory_peak_mb": round(torch.cuda.max_memory_allocated() / 2**20, 1) if on_cuda else None,
        "gpu_memory_reserved_peak_mb": round(torch.cuda.max_memory_reserved() / 2**20, 1) if on_cuda else None,
        "devices": {
            "field": str(mapper.trainer.field.device) if mapper.trainer is not None else None,
            "segmenter": str(getattr(mapper.segmenter, "device", "?")),
            "embedder": str(getattr(mapper.embedder, "device", "?")),
        },
        **chosen,
        "leaves": int(mapper.map.num_leaves),
        "instances": int(mapper.map.num_instances),
    }
    on_device = [v for v in result["devices"].values() if v is not None]
    result["all_on_device"] = all(v.split(":")[0] == device.split(":")[0] for v in on_device)
    if not on_cuda:
        result["plumbing_only"] = True
    return result, 0 if result["all_on_device"] else 1


def main(argv: list[str] | None = None) -> int:
    """Command line of the check: prints one JSON line; exit 0, 1 (a part not on the device) or 2 (no CUDA)."""
    parser = argparse.ArgumentParser(prog="gpu_check", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="frames to map (default 30)")
    parser.add_argument("--device", default="cuda", help="torch device (default cuda; cpu: a plumbing run)")
    parser.add_argument("--sam-checkpoint", default=None, help="a SAM ViT checkpoint (default: MobileSAM)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="a setting")
    args = parser.parse_args(argv)
    try:
        result, status = run_gpu_check(args.frames, args.device, args.sam_checkpoint, args.overrides)
    except Exception as exc:  # one JSON line whatever happens, naming the failure
        print(json.dumps({"cuda": None, "error": f"{type(exc).__name__}: {exc}"}))
        return 1
    print(json.dumps(result))
    return status


if __name__ == "__main__":
    sys.exit(main())
