"""Bad input on the command line: one row per input, each one ``o2vmap: error:`` line naming the key, file or
argument, exit code 1, no traceback, and no run folder left behind.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap import cli
from o2vmap.datasets import Frame, Intrinsics, write_o2v
from o2vmap.datasets.poses import quaternion_pose

K = Intrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)
FRAMES = 3


def _frames(n: int = FRAMES) -> list[Frame]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        pose = quaternion_pose(np.array([0.05 * i, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
        depth = np.full((K.height, K.width), 1.5, np.float32)
        rgb = rng.integers(0, 256, size=(K.height, K.width, 3), dtype=np.uint8)
        out.append(Frame(rgb=rgb, depth=depth, pose=pose, intrinsics=K, index=i, timestamp=i / 30))
    return out


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A good 3-frame o2v scene, one with 8-bit depth PNGs, one with a NaN pose line, and config files."""
    root = tmp_path_factory.mktemp("scenes")
    good = write_o2v(root / "good", _frames())
    eight_bit = write_o2v(root / "eight_bit", _frames())
    for png in sorted((eight_bit / "depth").glob("*.png")):
        assert cv2.imwrite(str(png), np.full((K.height, K.width), 150, np.uint8))
    nan_pose = write_o2v(root / "nan_pose", _frames())
    lines = (nan_pose / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(["nan"] + lines[1].split()[1:])
    (nan_pose / "poses.txt").write_text("\n".join(lines) + "\n")
    files = root / "configs"
    files.mkdir()
    (files / "broken.toml").write_text("[field.optim\niters_per_frame = 2\n")
    (files / "unknown.yaml").write_text("field:\n  optim:\n    iters_per_frame: 2\n    nope: 1\n")
    (files / "bad_value.json").write_text('{"core": {"voxel_size": "abc"}}')
    (files / "not_a_table.json").write_text("[1, 2]")
    return {"good": good, "eight_bit": eight_bit, "nan_pose": nan_pose, "configs": files}


def _map(scene: str, *extra: str) -> list[str]:
    return ["map", f"{{{scene}}}", "--out", "{out}", "--quiet", *extra]


# (id, argv with {scene} / {configs} / {out} placeholders, text the one error line must hold)
ROWS: list[tuple[str, list[str], str]] = [
    ("set-float-text", _map("good", "--set", "core.voxel_size=abc"), "--set core.voxel_size: expected a number"),
    ("set-float-list", _map("good", "--set", "core.voxel_size=[1,2]"), "core.voxel_size: expected a number"),
    ("set-backend-name", _map("good", "--set", "perception.segmenter=nope"), "perception.segmenter: expected one of"),
    ("set-range", _map("good", "--set", "field.optim.iters_per_frame=-1"), "field.optim.iters_per_frame: expected"),
    ("set-bool", _map("good", "--set", "field.enabled=maybe"), "field.enabled: expected true or false"),
    ("set-int-text", _map("good", "--set", "semantic_every=ten"), "semantic_every: expected an integer >= 1"),
    ("set-unknown-key", _map("good", "--set", "field.optim.nope=1"), "field.optim.nope: unknown key"),
    ("set-no-value", _map("good", "--set", "semantic_every"), "--set semantic_every: expected key=value"),
    ("set-old-options", _map("good", "--set", "perception.segmenter_options={}"), "now perception.segmenters."),
    (
        "set-backend-setting",
        _map("good", "--set", "perception.segmenters.felzenszwalb.scale=-3"),
        "perception.segmenters.felzenszwalb.scale: expected a number > 0",
    ),
    ("set-negative-seed", _map("good", "--set", "field.seed=-1"), "field.seed: expected an integer in [0,"),
    ("config-unparsable", _map("good", "--config", "{configs}/broken.toml"), "broken.toml: cannot parse"),
    ("config-unknown-key", _map("good", "--config", "{configs}/unknown.yaml"), "unknown.yaml: field.optim.nope"),
    ("config-bad-value", _map("good", "--config", "{configs}/bad_value.json"), "bad_value.json: core.voxel_size"),
    ("config-not-a-table", _map("good", "--config", "{configs}/not_a_table.json"), "not_a_table.json: expected"),
    ("config-missing", _map("good", "--config", "{configs}/missing.toml"), "missing.toml"),
    ("frames-empty", _map("good", "--frames", "5:2"), "--frames: '5:2' selects no frame of the 3 frames"),
    ("frames-past-end", _map("good", "--frames", "10:"), "--frames: '10:' selects no frame"),
    ("frames-syntax", _map("good", "--frames", "a:b"), "--frames: expected A:B:S"),
    ("depth-8-bit", _map("eight_bit"), "depth/000000.png: expected a 16-bit depth image, got an 8-bit one"),
    ("pose-nan", _map("nan_pose"), "poses.txt:2: invalid camera-to-world pose: non-finite"),
    ("model-cannot-be-built", _map("good", "--set", "perception.segmenter=sam"), "needs checkpoint"),
    ("dataset-missing", ["map", "{configs}/nowhere", "--out", "{out}"], "DATASET: folder or bag not found"),
    (
        "render-huge",
        ["render", "{out}", "--frame", "0", "--size", "100000x100000", "--out", "{configs}/x.png"],
        "--size: 100000x100000 is above the render cap",
    ),
    ("render-size-syntax", ["render", "{out}", "--frame", "0", "--size", "big", "--out", "{configs}/x.png"], "--size"),
    ("bench-field-old-root", ["bench", "field", "--set", "color_grid.levels=0"], "--set color_grid.levels"),
    ("bench-field-not-field", ["bench", "field", "--set", "core.voxel_size=0.08"], "only field.* settings apply"),
    ("bench-field-range", ["bench", "field", "--set", "field.sampling.n_stratified=-1"], "field.sampling.n_stratified"),
    ("sim-size", ["sim", "make", "{out}", "--size", "4x4"], "--size: expected WxH with integers >= 8"),
    ("demo-size", ["demo", "--out", "{out}", "--size", "320by240"], "--size: expected WxH"),
    ("bench-core-only", ["bench", "core", "--only", "nope"], "--only: unknown case"),
]


@pytest.mark.parametrize(("argv", "needle"), [(r[1], r[2]) for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_is_one_error_line(
    argv: list[str], needle: str, scenes: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    places = {k: str(v) for k, v in scenes.items()} | {"out": str(out)}
    args = []
    for a in argv:
        for key, value in places.items():
            a = a.replace("{" + key + "}", value)
        args.append(a)
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("o2vmap: error: ")]
    assert len(errors) == 1, err
    assert needle in errors[0], errors[0]
    assert "Traceback" not in err
    assert not out.exists(), f"{out} was left behind"


def test_the_console_entry_prints_no_traceback(scenes: dict[str, Path], tmp_path: Path) -> None:
    """The real process: exit code 1, one error line, nothing written."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "o2vmap.cli",
            "map",
            str(scenes["good"]),
            "--out",
            str(out),
            "--set",
            "core.voxel_size=abc",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "o2vmap: error: --set core.voxel_size: expected a number in (0.001, 100], got 'abc'"
    ]
    assert not out.exists()


def test_help_loads_no_torch_and_import_is_cheap() -> None:
    code = (
        "import sys\n"
        "import o2vmap\n"
        "assert 'torch' not in sys.modules and 'o2vmap._core' not in sys.modules, 'import o2vmap loaded torch'\n"
        "from o2vmap import cli\n"
        "for argv in (['--help'], ['map', '--help'], ['bench', 'field', '--help'], ['render', '--help']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print('torch' in sys.modules)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False"


def test_public_names() -> None:
    import o2vmap

    for name in o2vmap.__all__:
        assert getattr(o2vmap, name) is not None
    from o2vmap.config import MapperConfig
    from o2vmap.datasets import load
    from o2vmap.mapper import Mapper

    assert (o2vmap.Mapper, o2vmap.MapperConfig, o2vmap.load) == (Mapper, MapperConfig, load)
    with pytest.raises(AttributeError, match="nope"):
        o2vmap.nope  # noqa: B018


def test_every_command_is_registered_under_commands() -> None:
    import importlib

    for words, module, _ in cli.COMMANDS:
        assert module.startswith("o2vmap.commands."), words
        mod = importlib.import_module(module)
        assert callable(mod.add_arguments) and callable(mod.run), module


def test_expected_errors_print_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.error_line(KeyError("run: no such key")) == "o2vmap: error: run: no such key"
    assert cli.error_line(ValueError("two\nlines")) == "o2vmap: error: two lines"
    assert cli.error_line(MemoryError()).startswith("o2vmap: error: out of memory")
    assert "optional package" in cli.error_line(ModuleNotFoundError("No module named 'viser'"))
