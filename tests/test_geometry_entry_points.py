"""One geometry rule wherever a pose or intrinsics enter, and geometry/ at the bottom of the layers.

The same poses are admitted or refused alike by ``Mapper.add_frame``, ``render_relevance``, ``segment``, the agent
tools' ``render_view`` and ``o2vmap render --pose`` (issue 15 section 3, issue 17 section 1).
"""

from __future__ import annotations

import ast
import copy
import sys
from pathlib import Path

import numpy as np
import pytest

from mapper_fakes import TableEmbedder
from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame
from o2vmap.geometry import Intrinsics, look_at
from o2vmap.mapper import Mapper
from o2vmap.perception.gt import GroundTruthSegmenter

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "o2vmap"
W, H = 32, 24
K = Intrinsics(W, H, 30.0, 30.0, (W - 1) / 2, (H - 1) / 2)
GOOD = look_at((0.2, -0.1, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))


def _with_rotation(matrix: np.ndarray) -> np.ndarray:
    pose = GOOD.copy()
    pose[:3, :3] = GOOD[:3, :3] @ matrix
    return pose


POSES = {
    "rigid": (GOOD, True),
    "recorded-drift": (_with_rotation(np.eye(3) * (1 + 2e-4)), True),  # 7-Scenes-like rounding and drift
    "scaled-x3": (_with_rotation(np.eye(3) * 3.0), False),
    "sheared": (_with_rotation(np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])), False),
    "mirrored": (_with_rotation(np.diag([1.0, 1.0, -1.0])), False),
    "scaled-1.01": (_with_rotation(np.eye(3) * 1.01), False),
    "nan": (np.where(np.eye(4) > 0, np.nan, GOOD), False),
    "bottom-row": (np.vstack([GOOD[:3], [0.0, 0.1, 0.0, 1.0]]), False),
}


def _imports(path: Path) -> set[str]:
    """Top-level module names (and ``o2vmap.x.y`` paths) imported anywhere in a file."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_geometry_imports_only_numpy_opencv_and_the_standard_library() -> None:
    files = sorted((PACKAGE / "geometry").glob("*.py"))
    assert len(files) >= 5
    for path in files:
        for name in _imports(path):
            top = name.split(".")[0]
            allowed = top in {"numpy", "cv2", "__future__"} or top in sys.stdlib_module_names
            assert allowed or name.startswith("o2vmap.geometry"), f"{path.name} imports {name}"


def test_field_and_semantic_keep_their_layers() -> None:
    for path in sorted((PACKAGE / "field").glob("*.py")):
        assert not any(n.startswith("o2vmap.reference") for n in _imports(path)), f"field/{path.name}"
    for path in sorted((PACKAGE / "semantic").glob("*.py")):
        assert not any(n.startswith("o2vmap.field") for n in _imports(path)), f"semantic/{path.name}"
    # one home: the moved modules are gone, the names live in geometry
    for gone in ("datasets/intrinsics.py", "datasets/depth_holes.py"):
        assert not (PACKAGE / gone).exists()


def _mapper() -> Mapper:
    config = MapperConfig(semantic_every=1)
    config.field.enabled = False
    config.perception.min_mask_area = 0.0
    config.core.instance_min_points = 5
    return Mapper(config, segmenter=GroundTruthSegmenter(), embedder=TableEmbedder(["wall", "door", "x"]))


def _frame(index: int, pose: np.ndarray) -> Frame:
    instances = np.ones((H, W), np.int32)
    instances[:, W // 2 :] = 2
    frame = Frame(np.zeros((H, W, 3), np.uint8), np.full((H, W), 1.0, np.float32), GOOD, K, index, 0.0, instances)
    frame = copy.copy(frame)
    frame.pose = pose  # replaced after construction: the mapper must check it itself
    return frame


def _accepts(call: object) -> bool:
    try:
        call()  # type: ignore[operator]
    except ValueError as exc:
        assert "pose" in str(exc), str(exc)
        return False
    return True


@pytest.mark.parametrize("name", sorted(POSES))
def test_every_entry_point_applies_the_same_pose_rule(name: str, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from o2vmap import cli
    from o2vmap.agent.tools import MapTools

    pose, rigid = POSES[name]
    mapper = _mapper()
    mapper.add_frame(_frame(0, GOOD))
    tools = MapTools(mapper, intrinsics=K)
    verdicts = {
        "add_frame": _accepts(lambda: mapper.add_frame(_frame(1, pose))),
        "render_relevance": _accepts(lambda: mapper.render_relevance("wall", pose, K)),
        "segment": _accepts(lambda: mapper.segment("wall", pose, K)),
        "render_view": _accepts(lambda: tools.render_view(pose=pose.tolist(), query="wall")),
    }
    assert verdicts == dict.fromkeys(verdicts, rigid)
    # o2vmap render --pose checks the file before it opens the run folder (here: an empty one)
    pose_file = tmp_path / "pose.txt"
    np.savetxt(pose_file, pose)
    code = cli.main(["render", str(tmp_path / "no-run"), "--pose", str(pose_file), "--out", str(tmp_path / "v.png")])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("o2vmap: error: ") and "Traceback" not in err
    assert ("--pose" in err) != rigid, err  # refused for its pose, or (rigid) for the missing run folder


def test_every_entry_point_refuses_degenerate_intrinsics() -> None:
    from o2vmap.agent.viewpoint import object_view_pose

    mapper = _mapper()
    mapper.add_frame(_frame(0, GOOD))
    degenerate = np.diag([1e-30, 1e-30, 1.0])
    with pytest.raises(ValueError, match="intrinsics: fx = 1e-30"):
        mapper.render_relevance("wall", GOOD, degenerate, size=(W, H))
    with pytest.raises(ValueError, match="intrinsics: fx = 1e-30"):
        mapper.segment("wall", GOOD, degenerate, size=(W, H))
    with pytest.raises(ValueError, match="intrinsics_matrix: fx = 1e-30"):
        object_view_pose((0, 0, 1), (0, 0, 1), (0.1, 0.1, 1.1), degenerate, W, H)
    with pytest.raises(ValueError, match="Intrinsics: fx = 1e-30"):
        Intrinsics(W, H, 1e-30, 1e-30, 15.5, 11.5)
