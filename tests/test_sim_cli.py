"""``o2vmap sim make``: arguments, the folder it writes, and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from o2vmap.cli import main
from o2vmap.commands.arguments import parse_size
from o2vmap.datasets import load

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")


def test_parse_size() -> None:
    assert parse_size("320x240", "--size", minimum=8) == (320, 240)
    assert parse_size("64X48", "--size", minimum=8) == (64, 48)
    assert parse_size(None, "--size") is None
    for bad in ("320", "axb", "4x4", "1x2x3", "-8x8", ""):
        with pytest.raises(ValueError, match="--size: expected WxH"):
            parse_size(bad, "--size", minimum=8)


def test_sim_make_writes_a_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "scene"
    args = [
        "sim",
        "make",
        str(out),
        "--scene",
        "cluttered",
        "--frames",
        "3",
        "--seed",
        "4",
        "--size",
        "64x48",
    ]
    assert main(args) == 0
    assert "wrote 3 frames of scene 'cluttered'" in capsys.readouterr().out
    ds = load(out)
    assert ds.format == "o2v" and len(ds) == 3 and (ds.intrinsics.width, ds.intrinsics.height) == (64, 48)
    assert len(json.loads((out / "gt" / "queries.json").read_text())) >= 3
    first = ds[0]
    # same arguments again (with --overwrite) give the same files
    assert main([*args, "--overwrite"]) == 0
    again = load(out)[0]
    np.testing.assert_array_equal(first.rgb, again.rgb)
    np.testing.assert_array_equal(first.depth, again.depth)
    np.testing.assert_array_equal(first.pose, again.pose)
    # without --overwrite an existing folder is an error, not a traceback
    assert main(args) == 1
    assert "exists and is not empty (pass --overwrite" in capsys.readouterr().err


def test_sim_make_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "make", str(tmp_path / "x"), "--size", "big"]) == 1
    assert "--size: expected WxH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sim", "make", str(tmp_path / "x"), "--scene", "kitchen"])
    assert "invalid choice" in capsys.readouterr().err
    assert main(["sim", "make", str(tmp_path / "x"), "--frames", "0"]) == 1
    assert "--frames must be >= 1" in capsys.readouterr().err
