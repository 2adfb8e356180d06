"""State owned by the objects that have it: FieldTrainer and Mapper ``state_dict`` / ``load_state_dict`` / ``from_state``.

Round trips give the same renders and queries and continue identically; a state is a snapshot that later steps do not
change and that loads into several objects; malformed states are refused naming the part, leaving the mapper as it
was; and the layers keep to their imports (``mapper.py`` imports nothing from ``io/``, nothing below ``commands/``
imports ``commands/``).
"""

from __future__ import annotations

import ast
import copy
import io
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mapper_fakes import FixedSegmenter, TableEmbedder
from o2vmap import _core
from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame, Intrinsics
from o2vmap.field.config import FieldConfig
from o2vmap.field.trainer import FieldTrainer
from o2vmap.io.atomic import torch_bytes
from o2vmap.mapper import Mapper, MapperStateError

torch.set_num_threads(1)

W, H = 32, 24
K = Intrinsics(W, H, 30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
PACKAGE = Path(__file__).resolve().parents[1] / "python" / "o2vmap"


def _pose(tx: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = tx
    return pose


def _frame(index: int) -> Frame:
    """A wall 1 m ahead with a box 0.7 m ahead on its left; left and right halves are two colored objects."""
    depth = np.full((H, W), 1.0, np.float32)
    depth[6:18, 4:14] = 0.7
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, : W // 2] = (200, 40, 40)
    rgb[:, W // 2 :] = (30, 60, 220)
    inst = np.ones((H, W), np.int32)
    inst[:, W // 2 :] = 2
    return Frame(rgb, depth, _pose(0.03 * index), K, index, float(index), inst)


def _masks() -> np.ndarray:
    masks = np.zeros((2, H, W), bool)
    masks[0, :, : W // 2] = True
    masks[1, :, W // 2 :] = True
    return masks


def _field_config(row_adam: bool = True) -> FieldConfig:
    cfg = FieldConfig()
    cfg.sampling.num_rays = 96
    cfg.optim.first_frame_iters = 3
    cfg.optim.iters_per_frame = 2
    cfg.optim.keyframe_every = 1
    cfg.optim.row_adam = row_adam
    cfg.color_grid.levels = 1
    cfg.color_grid.table_size = 2**10
    cfg.render.n_coarse = 12
    return cfg


def _mapper_config(field: bool = True) -> MapperConfig:
    config = MapperConfig(semantic_every=1)
    config.field = _field_config()
    config.field.enabled = field
    config.perception.min_mask_area = 0.0
    config.perception.instance_point_stride = 1
    config.core.instance_min_points = 5
    return config


def _models() -> dict[str, Any]:
    return {"segmenter": FixedSegmenter(_masks()), "embedder": TableEmbedder(["mug", "bear"])}


def _step(trainer: FieldTrainer, index: int) -> float:
    frame = _frame(index)
    return trainer.step(rgb=frame.rgb, depth=frame.depth, pose=frame.pose, K=frame.intrinsics.matrix()).loss


def _trained(row_adam: bool = True, frames: int = 3) -> FieldTrainer:
    trainer = FieldTrainer(_core.VoxelMap(voxel_size=0.16), _field_config(row_adam))
    for i in range(frames):
        _step(trainer, i)
    return trainer


def _twin(trainer: FieldTrainer, state: dict[str, Any]) -> FieldTrainer:
    """A new trainer on a copy of ``trainer``'s map, loaded from ``state``."""
    other = FieldTrainer(_core.VoxelMap.from_bytes(trainer.voxel_map.to_bytes()), trainer.config)
    other.load_state_dict(state)
    return other


def _through_bytes(state: dict[str, Any]) -> dict[str, Any]:
    return torch.load(io.BytesIO(torch_bytes(state)), weights_only=True)


def _same_parameters(a: FieldTrainer, b: FieldTrainer) -> bool:
    sa, sb = a.field.state_dict(), b.field.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _render(trainer: FieldTrainer) -> tuple[np.ndarray, np.ndarray]:
    """Color and depth of a view between the mapped cameras."""
    view = trainer.render(_pose(0.05), K.matrix(), W, H)
    return np.asarray(view.color), np.asarray(view.depth)


# ---------------------------------------------------------------------------------------------- FieldTrainer


@pytest.mark.parametrize("row_adam", [True, False])
def test_trainer_state_round_trip_renders_and_trains_the_same(row_adam: bool) -> None:
    first = _trained(row_adam)
    second = _twin(first, _through_bytes(first.state_dict()))
    assert _same_parameters(first, second)
    assert (second.frames_seen, second.total_iterations, second.color_count) == (
        first.frames_seen,
        first.total_iterations,
        first.color_count,
    )
    assert len(second.keyframes) == len(first.keyframes) == 3
    color, depth = _render(first)
    assert depth.shape == (H, W) and (depth > 0).mean() > 0.5 and color.std() > 0
    assert all(np.array_equal(a, b) for a, b in zip((color, depth), _render(second), strict=True))
    # the optimiser states came along: the next steps are the same to the bit
    for index in (3, 4):
        assert _step(first, index) == _step(second, index)
    assert _same_parameters(first, second)


def test_trainer_state_is_a_snapshot_that_loads_into_several_trainers() -> None:
    trainer = _trained()
    state = trainer.state_dict()
    frozen = copy.deepcopy(state)
    _step(trainer, 3)  # trains on: the state does not change
    flat = lambda s: torch.cat([t.reshape(-1).float() for t in s["field"].values()])  # noqa: E731
    assert torch.equal(flat(state), flat(frozen))
    assert torch.equal(state["table_optimizer"]["exp_avg"][0], frozen["table_optimizer"]["exp_avg"][0])
    # one in-memory state into two trainers: each keeps its own copy (shared moments would make them differ)
    a, b = _twin(trainer, state), _twin(trainer, state)
    assert _step(a, 4) == _step(b, 4) and _same_parameters(a, b)
    assert torch.equal(flat(state), flat(frozen))


def test_trainer_refuses_states_that_do_not_fit() -> None:
    trainer = _trained(frames=1)
    good = _through_bytes(trainer.state_dict())
    rows: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
        ("empty", lambda s: s.clear(), "missing 'field', 'optimizer'"),
        ("missing keyframes", lambda s: s.pop("keyframes"), "missing 'keyframes'"),
        ("negative frames", lambda s: s.update(frames_seen=-1), "'frames_seen'"),
        ("text count", lambda s: s.update(total_iterations="3"), "'total_iterations'"),
        ("bool count", lambda s: s.update(color_count=True), "'color_count'"),
        ("color sum", lambda s: s.update(color_sum=[1.0, float("nan"), 0.0]), "'color_sum'"),
        ("keyframes not a list", lambda s: s.update(keyframes={"pose": 1}), "'keyframes'"),
        ("keyframe shapes", lambda s: s["keyframes"][0].update(u=torch.zeros(3)), "'keyframes'\\[0\\]"),
        ("keyframe measured", lambda s: s["keyframes"][0].update(measured=10**9), "'measured'"),
        ("no grid optimiser", lambda s: s.update(grid_optimizer=None), "color grid"),
        ("no row optimiser", lambda s: s.update(table_optimizer=None), "optim.row_adam"),
        ("capacity", lambda s: s.update(table_capacity=3), "'table_capacity'"),
        ("capacity off the doubling", lambda s: s.update(table_capacity=s["table_capacity"] + 1), "'table_capacity'"),
        ("extra tensor", lambda s: s["field"].update({"extra": torch.zeros(1)}), "extra \\['extra'\\]"),
        ("parameter shape", lambda s: s["field"].update({"tables.geometry": torch.zeros(2, 2)}), "does not fit"),
    ]
    for case, mutate, message in rows:
        state = copy.deepcopy(good)
        mutate(state)
        fresh = FieldTrainer(_core.VoxelMap.from_bytes(trainer.voxel_map.to_bytes()), trainer.config)
        with pytest.raises(ValueError, match=message):
            fresh.load_state_dict(state)
        # refused before anything changed
        assert fresh.frames_seen == 0 and not fresh.keyframes, case
        assert fresh.field.tables.capacity == trainer.config.tables.initial_capacity, case
    with pytest.raises(ValueError, match="expected a dict"):
        trainer.load_state_dict([good])  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- Mapper


def _mapped(frames: int = 3, field: bool = True) -> Mapper:
    mapper = Mapper(_mapper_config(field), **_models())
    for i in range(frames):
        mapper.add_frame(_frame(i))
    return mapper


def _answers(mapper: Mapper) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for text in ("mug", "bear"):
        out[text] = [(h.id, h.score, *h.centroid) for h in mapper.query(text, top_k=2)]
        out[text + " voxels"] = mapper.voxel_relevance(text)[1]
        out[text + " view"] = mapper.render_relevance(text, _pose(0.05), K)
    return out


def _same_answers(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


@pytest.mark.parametrize("field", [True, False])
def test_mapper_from_state_answers_and_continues_the_same(field: bool) -> None:
    mapper = _mapped(field=field)
    state = mapper.state_dict()
    assert isinstance(state["map"], bytes) and (state["trainer"] is None) != field
    again = Mapper.from_state(mapper.config, state, **_models())
    assert (again.frames_added, again.semantic_frames, again.totals) == (3, 3, mapper.totals)
    assert again.map.to_bytes() == mapper.map.to_bytes()
    before = _answers(mapper)
    assert _same_answers(before, _answers(again))
    assert before["mug"][0][1] == pytest.approx(1.0, abs=1e-3)
    # mapping on gives the same map and field
    for m in (mapper, again):
        m.add_frame(_frame(3))
    assert again.map.to_bytes() == mapper.map.to_bytes() and again.frames_added == 4
    if field:
        assert _same_parameters(mapper.trainer, again.trainer)
    assert _same_answers(_answers(mapper), _answers(again))


def test_from_state_builds_the_map_and_field_once(monkeypatch: pytest.MonkeyPatch) -> None:
    mapper = _mapped()
    state = mapper.state_dict()
    built: list[object] = []
    real_init = FieldTrainer.__init__

    def counting(self: FieldTrainer, *args: object, **kwargs: object) -> None:
        built.append(self)
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(FieldTrainer, "__init__", counting)
    voxel_map = _core.VoxelMap.from_bytes(state["map"])
    again = Mapper.from_state(mapper.config, state | {"map": voxel_map}, **_models())
    assert again.map is voxel_map and again.trainer is built[0] and len(built) == 1
    assert again.trainer.voxel_map is voxel_map
    assert _same_answers(_answers(mapper), _answers(again))


def test_load_state_dict_replaces_the_map_field_and_counters() -> None:
    mapper = _mapped()
    state = mapper.state_dict()
    other = Mapper(_mapper_config(), **_models())
    other.add_frame(_frame(5))
    other.load_state_dict(state)
    assert other.frames_added == 3 and other.map.to_bytes() == mapper.map.to_bytes()
    assert other.trainer.voxel_map is other.map and other.last_frame is None
    assert _same_answers(_answers(mapper), _answers(other))


def test_state_dict_integrates_pending_background_perception() -> None:
    config = _mapper_config(field=False)
    config.perception.background = True
    config.perception.max_pending = 8
    mapper = Mapper(config, **_models())
    for i in range(3):
        mapper.add_frame(_frame(i))
    state = mapper.state_dict()
    assert state["semantic_frames"] == 3 and not mapper._pending
    mapper.close()
    again = Mapper.from_state(config, state, **_models())
    assert again.query("mug")[0].id == mapper.query("mug")[0].id and int(again.map.num_instances) == 2


def test_bad_states_are_refused_naming_the_part_and_change_nothing() -> None:
    mapper = _mapped(frames=2)
    good = mapper.state_dict()
    other_dim = Mapper(_mapper_config(), segmenter=FixedSegmenter(_masks()), embedder=TableEmbedder(["a", "b"], dim=8))
    other_dim.add_frame(_frame(0))
    no_field = _mapped(frames=1, field=False).state_dict()
    rows: list[tuple[str, dict[str, Any] | object, str]] = [
        ("not a dict", [good], "state"),
        ("no map", {k: v for k, v in good.items() if k != "map"}, "map"),
        ("map as text", good | {"map": "map.o2vmap"}, "map"),
        ("map truncated", good | {"map": good["map"][:100]}, "map"),
        ("map of other features", good | {"map": other_dim.state_dict()["map"]}, "map"),
        ("no field", good | {"trainer": None}, "trainer"),
        ("field when disabled", no_field | {"trainer": good["trainer"]}, "trainer"),
        ("field not a dict", good | {"trainer": [1, 2]}, "trainer"),
        (
            "field missing a key",
            good | {"trainer": {k: v for k, v in good["trainer"].items() if k != "field"}},
            "trainer",
        ),
        ("no frame count", {k: v for k, v in good.items() if k != "frames_added"}, "frames_added"),
        ("negative frames", good | {"frames_added": -1}, "frames_added"),
        ("frames as text", good | {"frames_added": "2"}, "frames_added"),
        ("frames as bool", good | {"frames_added": True}, "frames_added"),
        ("more semantic frames", good | {"semantic_frames": 5}, "semantic_frames"),
        ("totals", good | {"totals": {"total": "slow"}}, "totals"),
        ("totals nan", good | {"totals": {"total": float("nan")}}, "totals"),
    ]
    target = _mapped(frames=1)
    before = (target.map.to_bytes(), target.frames_added, target.trainer, target.map)
    for case, state, key in rows:
        config = _mapper_config(field=case != "field when disabled")
        with pytest.raises(MapperStateError) as caught:
            Mapper.from_state(config, state, **_models())  # type: ignore[arg-type]
            pytest.fail(f"{case}: accepted")
        assert caught.value.key == key, case
        assert isinstance(caught.value, ValueError) and f"{key}" in str(caught.value), case
        if case == "field when disabled":
            continue
        with pytest.raises(MapperStateError):
            target.load_state_dict(state)  # type: ignore[arg-type]
            pytest.fail(f"{case}: accepted by load_state_dict")
        assert (target.map.to_bytes(), target.frames_added, target.trainer, target.map) == before, case


# ---------------------------------------------------------------------------------------------- layers


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports too), as absolute names."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1])
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return names


def test_mapper_imports_nothing_from_io() -> None:
    found = {n for n in _imports(PACKAGE / "mapper.py") if n == "o2vmap.io" or n.startswith("o2vmap.io.")}
    assert not found
    # and at run time: importing the mapper loads no run-folder module (it reaches io's PLY writer and the atomic
    # writes that uses through field/mesh.py today, a layering fault of its own)
    code = "import sys; import o2vmap.mapper; print(sorted(m for m in sys.modules if m.startswith('o2vmap.io.')))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert set(eval(result.stdout)) <= {"o2vmap.io.ply", "o2vmap.io.atomic"}, result.stdout


def test_nothing_below_the_commands_imports_them() -> None:
    from o2vmap.cli import COMMANDS

    # the subcommand modules the CLI registers are its top layer wherever they live (e.g. o2vmap.demo)
    entry_points = {module for _, module, _ in COMMANDS}
    offenders = {}
    for path in PACKAGE.rglob("*.py"):
        relative = path.relative_to(PACKAGE)
        module = ".".join(("o2vmap", *relative.with_suffix("").parts))
        if relative.parts[0] == "commands" or relative == Path("cli.py") or module in entry_points:
            continue
        bad = {n for n in _imports(path) if n.startswith(("o2vmap.commands", "o2vmap.cli"))}
        if bad:
            offenders[str(relative)] = sorted(bad)
    assert not offenders
    # the checker sees an import when there is one
    assert "o2vmap.commands.common" in _imports(PACKAGE / "commands" / "render.py")
    assert "o2vmap.io.run_access.run_poses" in _imports(PACKAGE / "agent" / "tools.py")
