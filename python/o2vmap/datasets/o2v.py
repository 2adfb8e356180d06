"""The project's own scene folder (see DESIGN.md): reader and writer.

```
scene/
  intrinsics.json     {"width", "height", "fx", "fy", "cx", "cy", "depth_scale"}
                      meters = png value / depth_scale
  poses.txt           one line per frame: 16 floats, row-major 4x4 camera-to-world, OpenCV camera
  rgb/000000.png      8-bit RGB (jpg accepted)
  depth/000000.png    16-bit; 0 = no measurement
  gt/instances/000000.png   optional: 16-bit instance id per pixel, 0 = none
  gt/objects.json     optional: {"<instance id>": {"class": "teddy bear"}, ...}
  gt/queries.json     optional: [{"text": "teddy bear", "classes": ["teddy bear"]}, ...]
                      default: one query per class
```
Frame ``i`` is the ``i``-th pose line (blank lines ignored) and its images are named ``{i:06d}``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np

from o2vmap.datasets.base import Dataset, FrameRecord, GroundTruth, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.frame import Frame
from o2vmap.datasets.images import SizeMismatch, write_png
from o2vmap.datasets.poses import InvalidPoses, accept_pose, read_pose_lines
from o2vmap.geometry import Intrinsics, pose_problem

FORMAT = "o2v"
_INTRINSICS_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")


def is_o2v(root: Path) -> bool:
    """Whether ``root`` looks like an o2v scene folder."""
    root = Path(root)
    return (root / "intrinsics.json").is_file() and (root / "poses.txt").is_file() and (root / "rgb").is_dir()


def read_intrinsics_json(path: Path) -> tuple[Intrinsics, float]:
    """Read ``intrinsics.json``.

    Args:
        path: The file.

    Returns:
        ``(intrinsics, depth_scale)``.

    Raises:
        FileNotFoundError: The file is missing.
        DatasetError: Invalid JSON, a missing key or a bad value (names the file and key).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object with keys {list(_INTRINSICS_KEYS)}")
    missing = [k for k in _INTRINSICS_KEYS if k not in data]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing} (expected {list(_INTRINSICS_KEYS)})")
    try:
        intrinsics = Intrinsics(data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"])
        scale = float(data["depth_scale"])
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: {exc}") from None
    if not scale > 0:
        raise DatasetError(f"{path}: depth_scale must be positive, got {data['depth_scale']}")
    return intrinsics, scale


def read_o2v(
    root: Path | str,
    *,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
    strict: bool = False,
    fps: float = 30.0,
) -> Dataset:
    """Open an o2v scene folder.

    Args:
        root: The scene folder.
        size_mismatch: Policy when a frame's color and depth differ in size.
        invalid_poses: ``"raise"`` (default) or ``"skip"`` for non-rigid poses; non-finite ones are
            always skipped.
        strict: Raise FileNotFoundError for a pose line without its images instead of skipping the frame.
        fps: Frame rate used for timestamps (``index / fps``); the format stores none.

    Returns:
        The dataset; ``ground_truth`` is set when ``gt/objects.json`` exists.

    Raises:
        FileNotFoundError: A required file or folder is missing.
        DatasetError: Malformed content (names the file and line).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"o2v scene folder not found: {root}")
    intrinsics, scale = read_intrinsics_json(root / "intrinsics.json")
    for sub in ("rgb", "depth"):
        if not (root / sub).is_dir():
            raise FileNotFoundError(f"o2v scene folder {root} has no {sub}/ folder")
    gt_dir = root / "gt"
    has_instances = (gt_dir / "instances").is_dir()
    skipped: list[Skipped] = []
    records: list[FrameRecord] = []
    lines = read_pose_lines(root / "poses.txt")
    for i, (line, pose) in enumerate(lines):
        source = f"{root / 'poses.txt'}:{line}"
        color = _find_color(root / "rgb", i)
        depth = root / "depth" / f"{i:06d}.png"
        instances = gt_dir / "instances" / f"{i:06d}.png" if has_instances else None
        missing = [p for p in (color, depth, instances) if p is not None and not p.is_file()]
        if missing:
            if strict:
                raise FileNotFoundError(f"{source}: frame {i} has no file {missing[0]}")
            skipped.append(Skipped(source, f"frame {i}: missing {', '.join(str(p) for p in missing)}"))
            continue
        if not accept_pose(pose, source, skipped, invalid_poses):
            continue
        records.append(FrameRecord(i, i / fps, color, depth, pose, instances))
    if not records:
        raise DatasetError(f"{root}: no usable frames ({len(lines)} pose lines, {len(skipped)} skipped)")
    notes = []
    extra = _count_images(root / "rgb") - len(lines)
    if extra > 0:
        notes.append(f"{extra} images in rgb/ have no pose line in poses.txt and are ignored")
    gt = read_ground_truth(gt_dir) if (gt_dir / "objects.json").is_file() else None
    return Dataset(
        root,
        FORMAT,
        intrinsics,
        records,
        depth_scale=scale,
        size_mismatch=size_mismatch,
        skipped=skipped,
        notes=notes,
        ground_truth=gt,
    )


def read_ground_truth(gt_dir: Path) -> GroundTruth:
    """Read ``gt/objects.json`` and ``gt/queries.json`` (default: one query per class).

    Args:
        gt_dir: The ``gt`` folder.

    Returns:
        The ground truth.

    Raises:
        DatasetError: Malformed JSON (names the file and line or key).
    """
    objects_path = Path(gt_dir) / "objects.json"
    raw = _read_json(objects_path)
    if not isinstance(raw, dict):
        raise DatasetError(f"{objects_path}: expected an object mapping instance ids to {{'class': name}}")
    objects: dict[int, dict[str, object]] = {}
    for key, value in raw.items():
        try:
            instance_id = int(key)
        except ValueError:
            raise DatasetError(f"{objects_path}: instance id {key!r} is not an integer") from None
        if not 0 < instance_id < 65536:
            raise DatasetError(f"{objects_path}: instance id {instance_id} outside 1..65535")
        if not isinstance(value, dict) or not isinstance(value.get("class"), str):
            raise DatasetError(f"{objects_path}: entry {key!r} must be an object with a string 'class'")
        objects[instance_id] = dict(value)
    queries_path = Path(gt_dir) / "queries.json"
    if queries_path.is_file():
        queries = _read_json(queries_path)
        if not isinstance(queries, list):
            raise DatasetError(f"{queries_path}: expected a list of {{'text', 'classes'}} objects")
        for n, q in enumerate(queries):
            if not isinstance(q, dict) or not isinstance(q.get("text"), str) or not isinstance(q.get("classes"), list):
                raise DatasetError(f"{queries_path}: entry {n} must be an object with 'text' and a 'classes' list")
    else:
        classes = sorted({str(v["class"]) for v in objects.values()})
        queries = [{"text": c, "classes": [c]} for c in classes]
    return GroundTruth(objects=objects, queries=queries)


class O2VWriter:
    """Write frames into an o2v scene folder, one at a time (a context manager, or call :meth:`close`)."""

    def __init__(
        self,
        root: Path | str,
        intrinsics: Intrinsics,
        *,
        depth_scale: float = 1000.0,
        overwrite: bool = False,
    ) -> None:
        """Create the folder.

        Args:
            root: Scene folder to create.
            intrinsics: Intrinsics of every frame written.
            depth_scale: Stored units per meter; the largest depth written is ``65535 / depth_scale``.
            overwrite: Replace an existing non-empty folder instead of raising FileExistsError.
        """
        self.root = Path(root)
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
            shutil.rmtree(self.root)
        (self.root / "rgb").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self._poses: list[np.ndarray] = []
        self._closed = False
        _write_json(self.root / "intrinsics.json", {**intrinsics.to_dict(), "depth_scale": self.depth_scale})

    def __len__(self) -> int:
        """Frames written so far."""
        return len(self._poses)

    def write(self, frame: Frame) -> None:
        """Append one frame (named by its position in the folder, not by ``frame.index``).

        Args:
            frame: The frame; its intrinsics must equal the writer's.

        Raises:
            ValueError: Different intrinsics, an invalid pose, or depth not representable in 16 bits at
                this scale.
        """
        if self._closed:
            raise RuntimeError(f"O2VWriter for {self.root} is closed")
        i = len(self._poses)
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"frame {i}: intrinsics {frame.intrinsics} differ from the writer's {self.intrinsics}")
        problem = pose_problem(frame.pose)
        if problem is not None:
            raise ValueError(f"frame {i}: invalid pose: {problem}")
        depth = frame.depth
        if not np.all(np.isfinite(depth)) or depth.min(initial=0.0) < 0:
            raise ValueError(f"frame {i}: depth must be finite and >= 0 (0 = no measurement)")
        stored = np.rint(depth.astype(np.float64) * self.depth_scale)
        if stored.max(initial=0.0) > 65535:
            raise ValueError(
                f"frame {i}: depth {float(depth.max()):.3f} m exceeds {65535 / self.depth_scale:.3f} m,"
                f" the 16-bit range at depth_scale {self.depth_scale}"
            )
        write_png(self.root / "rgb" / f"{i:06d}.png", frame.rgb)
        write_png(self.root / "depth" / f"{i:06d}.png", stored.astype(np.uint16))
        if frame.instances is not None:
            if frame.instances.min(initial=0) < 0 or frame.instances.max(initial=0) > 65535:
                raise ValueError(f"frame {i}: instance ids must lie in 0..65535")
            write_png(self.root / "gt" / "instances" / f"{i:06d}.png", frame.instances.astype(np.uint16))
        self._poses.append(np.asarray(frame.pose, dtype=np.float64))

    def close(
        self,
        objects: Mapping[int, Mapping[str, object]] | None = None,
        queries: Sequence[Mapping[str, object]] | None = None,
    ) -> None:
        """Write ``poses.txt`` and, when given, ``gt/objects.json`` and ``gt/queries.json``.

        Args:
            objects: Instance id -> attributes (at least ``"class"``).
            queries: ``[{"text": ..., "classes": [...]}, ...]``.
        """
        if self._closed:
            return
        lines = [" ".join(f"{v:.17g}" for v in pose.reshape(-1)) for pose in self._poses]
        (self.root / "poses.txt").write_text("".join(line + "\n" for line in lines))
        if objects is not None:
            _write_json(self.root / "gt" / "objects.json", {str(k): dict(v) for k, v in sorted(objects.items())})
        if queries is not None:
            _write_json(self.root / "gt" / "queries.json", [dict(q) for q in queries])
        self._closed = True

    def __enter__(self) -> O2VWriter:
        """Enter the context."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Close the writer; the frames written so far get their poses even when an exception escapes."""
        self.close()


def write_o2v(
    root: Path | str,
    frames: Iterable[Frame],
    *,
    depth_scale: float = 1000.0,
    objects: Mapping[int, Mapping[str, object]] | None = None,
    queries: Sequence[Mapping[str, object]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write frames (all with the same intrinsics) into a new o2v scene folder.

    Args:
        root: Scene folder to create.
        frames: The frames, e.g. a :class:`~o2vmap.datasets.base.Dataset` of any format.
        depth_scale: Stored depth units per meter.
        objects: Optional ``gt/objects.json`` content.
        queries: Optional ``gt/queries.json`` content.
        overwrite: Replace an existing non-empty folder.

    Returns:
        The folder.
    """
    writer: O2VWriter | None = None
    for frame in frames:
        if writer is None:
            writer = O2VWriter(root, frame.intrinsics, depth_scale=depth_scale, overwrite=overwrite)
        writer.write(frame)
    if writer is None:
        raise ValueError(f"write_o2v({root}): no frames to write")
    writer.close(objects, queries)
    return writer.root


def _find_color(folder: Path, i: int) -> Path:
    for ext in (".png", ".jpg", ".jpeg"):
        path = folder / f"{i:06d}{ext}"
        if path.is_file():
            return path
    return folder / f"{i:06d}.png"


def _count_images(folder: Path) -> int:
    return sum(1 for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: invalid JSON: {exc.msg}") from None


def _write_json(path: Path, data: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
