"""A tiny mapped run folder shared by the agent tests: built once per pytest session, reused by each module.

The run is the one of ``tests/test_cli_run.py`` (same scene size and SETTINGS: 8 frames at 64x48 of the
``tabletop`` sim, gt segmenter + oracle embedder, SIMULATED features, no model weights).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from o2vmap import cli
from test_cli_run import FRAMES, HEIGHT, SETTINGS, WIDTH, _objects, _visible_class

__all__ = ["FRAMES", "HEIGHT", "WIDTH", "build_run", "known_object"]


def build_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``(scene, run_dir)``, mapped on first use in this session's base temporary folder."""
    from o2vmap.datasets.sim import make_scene

    root = tmp_path_factory.getbasetemp() / "agent_run"
    scene, run = root / "tabletop", root / "run"
    if not (root / "done").is_file():
        shutil.rmtree(root, ignore_errors=True)
        make_scene(scene, "tabletop", FRAMES, 0, WIDTH, HEIGHT)
        args = ["map", str(scene), "--out", str(run), "--quiet", "--save-every", "0"]
        for item in SETTINGS:
            args += ["--set", item]
        assert cli.main(args) == 0
        (root / "done").write_text("ok")
    return scene, run


def known_object(scene: Path) -> tuple[str, np.ndarray]:
    """The most visible object's class (not the table) and its true position (center of its ground-truth box)."""
    name = _visible_class(scene)
    boxes = [o for o in _objects(scene).values() if o["class"] == name]
    assert len(boxes) == 1, f"expected one {name!r} in the scene"
    return name, 0.5 * (np.array(boxes[0]["aabb_min"]) + np.array(boxes[0]["aabb_max"]))
