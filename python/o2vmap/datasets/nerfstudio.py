"""nerfstudio data folders (``transforms.json``): reader and writer.

```
scene/
  transforms.json   {"camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", ["k1", "k2", "k3", "p1", "p2"],
                     ["depth_unit_scale_factor"], "frames": [{"file_path", "depth_file_path",
                     "transform_matrix", [per-frame "fl_x", "fl_y", "cx", "cy", "w", "h", ...]}, ...]}
  images/frame_00001.png ...
  depth/frame_00001.png ...    16-bit, metres = value * depth_unit_scale_factor (default 0.001); or .npy
```

Conventions converted here:

- ``transform_matrix`` is camera-to-world in the OpenGL camera convention (x right, y up, z backwards, as nerfstudio,
  NeRF and Blender use); o2vmap's is OpenCV (x right, y down, z forward): ``T_cv = T_gl @ diag(1, -1, -1, 1)``.
- nerfstudio places the centre of pixel ``(i, j)`` at ``(i + 0.5, j + 0.5)`` (its rays use a 0.5 pixel offset,
  as COLMAP does), o2vmap at ``(i, j)``: ``cx_o2v = cx - 0.5``, ``cy_o2v = cy - 0.5``.
- Intrinsics and distortion given at the top level are shared; a frame's own keys override them. ``OPENCV``
  distortion (``k1 k2 p1 p2``, optional ``k3``) is undistorted (keeping ``K``); other camera models with non-zero
  coefficients are refused.
- ``depth_unit_scale_factor`` (metres per stored unit) is read from ``transforms.json`` when it is there, else
  nerfstudio's default 0.001 (millimetres), or the reader's argument.

The writer also stores o2vmap's ground truth beside nerfstudio's files (nerfstudio ignores it): per-frame instance
images ``gt/instances/frame_00001.png`` named by the frame key ``o2vmap_instances_file_path``, and
``gt/objects.json`` / ``gt/queries.json`` as in the o2v format.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from o2vmap.datasets.base import Dataset, FrameRecord, GroundTruth, Skipped
from o2vmap.datasets.distortion import check_distortion, undistort
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.frame import Frame
from o2vmap.datasets.images import (
    SizeMismatch,
    image_size,
    match_sizes,
    read_color,
    read_depth,
    read_instances,
    write_png,
)
from o2vmap.datasets.o2v import read_ground_truth
from o2vmap.datasets.poses import InvalidPoses, accept_pose
from o2vmap.geometry import Intrinsics, pose_problem

FORMAT = "nerfstudio"
TRANSFORMS = "transforms.json"
DEFAULT_DEPTH_UNIT_SCALE_FACTOR = 1e-3
"""Metres per stored depth unit when ``transforms.json`` says nothing (nerfstudio's own default: millimetres)."""
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Flips y and z: an OpenCV camera frame to OpenGL's and back (its own inverse)."""
INSTANCES_KEY = "o2vmap_instances_file_path"
"""Frame key of the o2vmap ground-truth instance image (not a nerfstudio key; nerfstudio ignores it)."""
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4")
_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE", "OPENCV", "")


def is_nerfstudio(root: Path) -> bool:
    """Whether ``root`` is a folder with a ``transforms.json``."""
    root = Path(root)
    return root.is_dir() and (root / TRANSFORMS).is_file()


def opencv_from_opengl(matrix: np.ndarray) -> np.ndarray:
    """A camera-to-world pose of an OpenGL camera as the pose of the OpenCV camera at the same place.

    Example:
        >>> opencv_from_opengl(np.eye(4))[:3, :3].tolist()
        [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    """
    return np.asarray(matrix, np.float64) @ OPENGL_FROM_OPENCV


@dataclass(frozen=True)
class NerfstudioFrameRecord(FrameRecord):
    """A frame with its own camera (nerfstudio allows per-frame intrinsics and distortion)."""

    intrinsics: Intrinsics | None = None
    coefficients: tuple[float, ...] | None = None
    """plumb_bob coefficients to undistort with, or None."""
    depth_unit_scale_factor: float = DEFAULT_DEPTH_UNIT_SCALE_FACTOR


class NerfstudioDataset(Dataset):
    """A :class:`~o2vmap.datasets.base.Dataset` of a nerfstudio folder (per-frame cameras, ``.npy`` depth)."""

    def _load(self, record: FrameRecord) -> Frame:
        assert isinstance(record, NerfstudioFrameRecord) and record.intrinsics is not None
        k = record.intrinsics
        rgb = read_color(record.color)
        if record.depth.suffix.lower() == ".npy":
            depth = _read_npy_depth(record.depth, record.depth_unit_scale_factor)
        else:
            depth = read_depth(record.depth, 1.0 / record.depth_unit_scale_factor)
        if rgb.shape[:2] != (k.height, k.width):
            raise DatasetError(
                f"{record.color}: image is {rgb.shape[1]}x{rgb.shape[0]} but {TRANSFORMS} says {k.width}x{k.height}"
            )
        rgb, depth = match_sizes(rgb, depth, self.size_mismatch, f"{record.color} / {record.depth}")
        if record.coefficients is not None:
            rgb = undistort(rgb, k, record.coefficients, depth=False)
            depth = undistort(depth, k, record.coefficients, depth=True)
        instances = None
        if record.instances is not None:
            instances = read_instances(record.instances)
            if instances.shape != depth.shape:
                raise DatasetError(f"{record.instances}: instance image is not {k.width}x{k.height}")
        return Frame(rgb, depth, record.pose.copy(), k, record.index, record.timestamp, instances)


def _read_npy_depth(path: Path, factor: float) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    try:
        raw = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise DatasetError(f"{path}: cannot read the depth array: {exc}") from None
    raw = np.squeeze(raw)
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.number):
        raise DatasetError(f"{path}: expected a 2-D numeric depth array, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) * np.float32(factor)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def _number(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DatasetError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _camera(meta: Mapping[str, Any], frame: Mapping[str, Any], color: Path, where: str) -> tuple[Intrinsics, Any]:
    """The frame's intrinsics (o2vmap convention) and distortion coefficients (None: none)."""
    merged = {**{k: meta[k] for k in (*_INTRINSIC_KEYS, *_DISTORTION_KEYS, "camera_angle_x") if k in meta}}
    merged.update({k: frame[k] for k in (*_INTRINSIC_KEYS, *_DISTORTION_KEYS, "camera_angle_x") if k in frame})
    if "w" in merged and "h" in merged:
        w, h = int(_number(merged["w"], "w", where)), int(_number(merged["h"], "h", where))
    else:
        w, h = image_size(color)
    if "fl_x" not in merged and "camera_angle_x" in merged:
        merged["fl_x"] = 0.5 * w / math.tan(0.5 * _number(merged["camera_angle_x"], "camera_angle_x", where))
    if "fl_x" not in merged:
        raise DatasetError(f"{where}: no focal length (fl_x) at the top level or in the frame")
    fx = _number(merged["fl_x"], "fl_x", where)
    fy = _number(merged.get("fl_y", fx), "fl_y", where)
    cx = _number(merged.get("cx", w / 2.0), "cx", where) - 0.5
    cy = _number(merged.get("cy", h / 2.0), "cy", where) - 0.5
    try:
        k = Intrinsics(w, h, fx, fy, cx, cy)
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}") from None
    model = str(frame.get("camera_model", meta.get("camera_model", ""))).upper()
    coeffs = [float(_number(merged.get(key, 0.0), key, where)) for key in ("k1", "k2", "p1", "p2", "k3")]
    k4 = _number(merged.get("k4", 0.0), "k4", where)
    if model not in _PINHOLE_MODELS:
        if any(abs(c) > 0 for c in (*coeffs, k4)):
            raise DatasetError(
                f"{where}: camera_model {model} with distortion {coeffs + [k4]} is not supported (only OPENCV is"
                " undistorted); undistort the images first"
            )
        return k, None
    if abs(k4) > 0:
        raise DatasetError(f"{where}: k4 is not a coefficient of the {model or 'OPENCV'} camera model")
    return k, check_distortion("plumb_bob", tuple(coeffs), where)


def _file(root: Path, value: Any, key: str, where: str) -> Path:
    if not isinstance(value, str) or not value:
        raise DatasetError(f"{where}: {key} must be a non-empty path string, got {value!r}")
    path = Path(value)
    path = path if path.is_absolute() else root / path
    if not path.suffix and not path.is_file():  # Blender-style paths without an extension
        for ext in (".png", ".jpg", ".jpeg"):
            if path.with_suffix(ext).is_file():
                return path.with_suffix(ext)
    return path


def _pose(value: Any, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: transform_matrix must be a 4x4 (or 3x4) list of numbers") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise DatasetError(f"{where}: transform_matrix must be 4x4 (or 3x4), got shape {m.shape}")
    return opencv_from_opengl(m)


def read_nerfstudio(
    root: Path | str,
    *,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
    depth_unit_scale_factor: float | None = None,
    fps: float = 30.0,
) -> NerfstudioDataset:
    """Open a nerfstudio data folder (see the module docstring for the conventions converted).

    Args:
        root: The folder holding ``transforms.json``.
        size_mismatch: Policy when a frame's color and depth differ in size.
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses; non-finite ones are always skipped.
        depth_unit_scale_factor: Metres per stored depth unit, overriding ``transforms.json`` and the 0.001 default.
        fps: Frame rate for timestamps (``index / fps``); nerfstudio stores none.

    Returns:
        The dataset; frame ``index`` is the frame's position in ``frames``; ground truth when ``gt/objects.json``
        exists.

    Raises:
        FileNotFoundError: The folder or ``transforms.json`` is missing.
        DatasetError: Malformed ``transforms.json`` (names the key and frame), no depth, no usable frame.
    """
    root = Path(root)
    path = root / TRANSFORMS
    if not path.is_file():
        raise FileNotFoundError(f"nerfstudio folder {root} has no {TRANSFORMS}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: invalid JSON: {exc.msg}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise DatasetError(f"{path}: expected an object with a 'frames' list")
    if depth_unit_scale_factor is not None:
        factor = float(depth_unit_scale_factor)
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"depth_unit_scale_factor: expected metres per unit > 0, got {depth_unit_scale_factor!r}")
    else:
        factor = _number(
            meta.get("depth_unit_scale_factor", DEFAULT_DEPTH_UNIT_SCALE_FACTOR), "depth_unit_scale_factor", str(path)
        )
        if not factor > 0:
            raise DatasetError(f"{path}: depth_unit_scale_factor must be > 0, got {factor}")
    frames = meta["frames"]
    if not any(isinstance(f, dict) and "depth_file_path" in f for f in frames):
        raise DatasetError(
            f"{path}: no frame has a depth_file_path; o2vmap maps RGB-D data (add depth images to the folder)"
        )
    skipped: list[Skipped] = []
    records: list[NerfstudioFrameRecord] = []
    for i, frame in enumerate(frames):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise DatasetError(f"{where}: each frame needs file_path and transform_matrix")
        color = _file(root, frame["file_path"], "file_path", where)
        if "depth_file_path" not in frame:
            skipped.append(Skipped(where, "no depth_file_path"))
            continue
        depth = _file(root, frame["depth_file_path"], "depth_file_path", where)
        instances = _file(root, frame[INSTANCES_KEY], INSTANCES_KEY, where) if INSTANCES_KEY in frame else None
        missing = [p for p in (color, depth, instances) if p is not None and not p.is_file()]
        if missing:
            skipped.append(Skipped(where, f"missing {', '.join(str(p) for p in missing)}"))
            continue
        pose = _pose(frame["transform_matrix"], where)
        if not accept_pose(pose, where, skipped, invalid_poses):
            continue
        k, coeffs = _camera(meta, frame, color, where)
        records.append(NerfstudioFrameRecord(i, i / fps, color, depth, pose, instances, k, coeffs, factor))
    if not records:
        raise DatasetError(f"{path}: no usable frames ({len(frames)} listed, {len(skipped)} skipped)")
    notes = []
    cameras = {r.intrinsics for r in records}
    if len(cameras) > 1:
        notes.append(f"{len(cameras)} different cameras: each frame carries its own intrinsics")
    if any(r.coefficients is not None for r in records):
        notes.append("OPENCV distortion undistorted (the camera matrix is kept)")
    gt_dir = root / "gt"
    gt: GroundTruth | None = read_ground_truth(gt_dir) if (gt_dir / "objects.json").is_file() else None
    first = records[0].intrinsics
    assert first is not None
    return NerfstudioDataset(
        root,
        FORMAT,
        first,
        records,
        depth_scale=1.0 / factor,
        size_mismatch=size_mismatch,
        skipped=skipped,
        notes=notes,
        ground_truth=gt,
    )


class NerfstudioWriter:
    """Write frames into a new nerfstudio folder, one at a time (a context manager, or call :meth:`close`)."""

    def __init__(
        self,
        root: Path | str,
        intrinsics: Intrinsics,
        *,
        depth_unit_scale_factor: float = DEFAULT_DEPTH_UNIT_SCALE_FACTOR,
        overwrite: bool = False,
    ) -> None:
        """Create the folder.

        Args:
            root: Folder to create.
            intrinsics: Intrinsics of every frame written (o2vmap convention; written in nerfstudio's).
            depth_unit_scale_factor: Metres per stored 16-bit unit (0.001: millimetres, what nerfstudio assumes by
                default); the largest depth written is ``65535 * depth_unit_scale_factor``.
            overwrite: Replace an existing non-empty folder instead of raising FileExistsError.
        """
        self.root = Path(root)
        if not (math.isfinite(depth_unit_scale_factor) and depth_unit_scale_factor > 0):
            raise ValueError(f"depth_unit_scale_factor must be > 0, got {depth_unit_scale_factor}")
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
            shutil.rmtree(self.root)
        (self.root / "images").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        self.intrinsics = intrinsics
        self.factor = float(depth_unit_scale_factor)
        self._frames: list[dict[str, Any]] = []
        self._closed = False

    def __len__(self) -> int:
        """Frames written so far."""
        return len(self._frames)

    def write(self, frame: Frame) -> None:
        """Append one frame (named ``frame_00001`` ... by its position, as ``ns-process-data`` names them).

        Raises:
            ValueError: Different intrinsics, an invalid pose, depth not representable in 16 bits.
        """
        if self._closed:
            raise RuntimeError(f"NerfstudioWriter for {self.root} is closed")
        n = len(self._frames)
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"frame {n}: intrinsics {frame.intrinsics} differ from the writer's {self.intrinsics}")
        problem = pose_problem(frame.pose)
        if problem is not None:
            raise ValueError(f"frame {n}: invalid pose: {problem}")
        depth = frame.depth
        if not np.all(np.isfinite(depth)) or depth.min(initial=0.0) < 0:
            raise ValueError(f"frame {n}: depth must be finite and >= 0 (0 = no measurement)")
        stored = np.rint(depth.astype(np.float64) / self.factor)
        if stored.max(initial=0.0) > 65535:
            raise ValueError(
                f"frame {n}: depth {float(depth.max()):.3f} m exceeds {65535 * self.factor:.3f} m, the 16-bit range"
                f" at depth_unit_scale_factor {self.factor}"
            )
        name = f"frame_{n + 1:05d}.png"
        write_png(self.root / "images" / name, frame.rgb)
        write_png(self.root / "depth" / name, stored.astype(np.uint16))
        entry: dict[str, Any] = {
            "file_path": f"images/{name}",
            "depth_file_path": f"depth/{name}",
            "transform_matrix": (np.asarray(frame.pose, np.float64) @ OPENGL_FROM_OPENCV).tolist(),
        }
        if frame.instances is not None:
            if frame.instances.min(initial=0) < 0 or frame.instances.max(initial=0) > 65535:
                raise ValueError(f"frame {n}: instance ids must lie in 0..65535")
            write_png(self.root / "gt" / "instances" / name, frame.instances.astype(np.uint16))
            entry[INSTANCES_KEY] = f"gt/instances/{name}"
        self._frames.append(entry)

    def close(
        self,
        objects: Mapping[int, Mapping[str, object]] | None = None,
        queries: Sequence[Mapping[str, object]] | None = None,
    ) -> None:
        """Write ``transforms.json`` and, when given, ``gt/objects.json`` and ``gt/queries.json``."""
        if self._closed:
            return
        k = self.intrinsics
        meta: dict[str, Any] = {
            "camera_model": "OPENCV",
            "fl_x": k.fx,
            "fl_y": k.fy,
            "cx": k.cx + 0.5,
            "cy": k.cy + 0.5,
            "w": k.width,
            "h": k.height,
            "k1": 0.0,
            "k2": 0.0,
            "p1": 0.0,
            "p2": 0.0,
            "depth_unit_scale_factor": self.factor,
            "frames": self._frames,
        }
        _write_json(self.root / TRANSFORMS, meta)
        if objects is not None:
            _write_json(self.root / "gt" / "objects.json", {str(k): dict(v) for k, v in sorted(objects.items())})
        if queries is not None:
            _write_json(self.root / "gt" / "queries.json", [dict(q) for q in queries])
        self._closed = True

    def __enter__(self) -> NerfstudioWriter:
        """Enter the context."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Close the writer; the frames written so far are listed even when an exception escapes."""
        self.close()


def write_nerfstudio(
    root: Path | str,
    frames: Iterable[Frame],
    *,
    depth_unit_scale_factor: float = DEFAULT_DEPTH_UNIT_SCALE_FACTOR,
    objects: Mapping[int, Mapping[str, object]] | None = None,
    queries: Sequence[Mapping[str, object]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write frames (all with the same intrinsics) into a new nerfstudio folder.

    Args:
        root: Folder to create.
        frames: The frames, e.g. a :class:`~o2vmap.datasets.base.Dataset` of any format.
        depth_unit_scale_factor: Metres per stored depth unit.
        objects: Optional ground truth ``gt/objects.json`` content.
        queries: Optional ``gt/queries.json`` content.
        overwrite: Replace an existing non-empty folder.

    Returns:
        The folder.
    """
    writer: NerfstudioWriter | None = None
    for frame in frames:
        if writer is None:
            writer = NerfstudioWriter(
                root, frame.intrinsics, depth_unit_scale_factor=depth_unit_scale_factor, overwrite=overwrite
            )
        writer.write(frame)
    if writer is None:
        raise ValueError(f"write_nerfstudio({root}): no frames to write")
    writer.close(objects, queries)
    return writer.root


def _write_json(path: Path, data: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)
