"""The 7-Scenes / 3DMatch / tsdf-fusion layout: ``frame-XXXXXX.{color.jpg,depth.png,pose.txt}``.

Depth is 16-bit millimetres; 0 and 65535 mean no measurement. ``camera-intrinsics.txt`` holds the 3x3 camera
matrix of the depth camera (7-Scenes itself ships none: its published values fx = fy = 585, cx = 320, cy = 240
are used then, and noted).

Raw 7-Scenes frames are not registered: the color image comes from the Kinect's RGB camera (fx = fy = 525),
the depth image from its IR camera (fx = fy = 585), so one pixel index looks along two different rays. The
reader registers color to depth (:func:`o2vmap.datasets.registration.register_color`) with the color camera
of ``color-intrinsics.txt`` when the folder has one, else, when the depth camera is the 7-Scenes one, with
the Kinect RGB values :data:`KINECT_RGB` and the RGB camera's 2.5 cm offset
:data:`KINECT_RGB_TRANSLATION` (registered through each frame's depth; noted in the dataset's notes). Pass
``color_intrinsics="none"`` for folders whose color is already registered.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import numpy as np

from o2vmap.datasets.base import Dataset, Skipped
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.images import SizeMismatch, image_size
from o2vmap.datasets.poses import InvalidPoses, records_from_pose_files
from o2vmap.datasets.registration import check_translation
from o2vmap.geometry import Intrinsics

FORMAT = "sevenscenes"
DEPTH_SCALE = 1000.0
INVALID_DEPTH = (65535,)
_POSE = re.compile(r"^frame-(\d+)\.pose\.txt$")
SEVENSCENES_DEPTH = (585.0, 585.0, 320.0, 240.0)
"""fx, fy, cx, cy of the 7-Scenes depth camera at 640x480 (the values its authors publish)."""
KINECT_RGB = (525.0, 525.0, 320.0, 240.0)
"""fx, fy, cx, cy of the Kinect v1 RGB camera at 640x480, the color camera of raw 7-Scenes frames."""
KINECT_RGB_TRANSLATION = (-0.025, 0.0, 0.0)
"""The Kinect v1 RGB camera's offset from its IR (depth) camera, meters: a depth-camera point ``X`` is ``X + t``
in the RGB camera (the RGB camera sits 2.5 cm beside the IR camera, on its +x side). Checked on the 7-Scenes
kitchen: colors of frames ``i`` and ``i + 6`` (``i = 0, 8, ..., 88``) warped onto each other through the depth
agree best for ``tx`` between -0.02 and -0.025 (28.27 dB) against 27.80 dB for ``tx = 0`` and 27.37 dB for
``tx = +0.02``."""


def is_sevenscenes(root: Path) -> bool:
    """Whether ``root`` holds ``frame-*.pose.txt`` files (or ``seq-*`` folders of them, to explain those)."""
    root = Path(root)
    return root.is_dir() and (any(root.glob("frame-*.pose.txt")) or any(root.glob("seq-*/frame-*.pose.txt")))


def read_camera_intrinsics(path: Path, width: int, height: int) -> Intrinsics:
    """Read a 3x3 camera matrix text file (``camera-intrinsics.txt``).

    Args:
        path: The file.
        width: Image width the matrix applies to.
        height: Image height.

    Returns:
        The intrinsics.

    Raises:
        DatasetError: Not 3 lines of 3 numbers (names the file and line).
    """
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(t) for t in line.split()]
        except ValueError:
            raise DatasetError(f"{path}:{number}: cannot parse numbers: {line.strip()[:80]!r}") from None
        if len(values) != 3:
            raise DatasetError(f"{path}:{number}: expected 3 numbers per line, got {len(values)}")
        rows.append(values)
    if len(rows) != 3:
        raise DatasetError(f"{path}: expected a 3x3 matrix (3 lines), got {len(rows)} lines")
    return Intrinsics.from_matrix(np.array(rows), width, height)


def read_sevenscenes(
    root: Path | str,
    *,
    intrinsics: Intrinsics | None = None,
    depth_scale: float | None = None,
    size_mismatch: SizeMismatch = "reject",
    invalid_poses: InvalidPoses = "raise",
    fps: float = 30.0,
    color_intrinsics: Intrinsics | Literal["auto", "none"] = "auto",
    color_translation: tuple[float, float, float] | Literal["auto"] | None = "auto",
) -> Dataset:
    """Open a 7-Scenes style folder (one sequence, frames side by side).

    Args:
        root: The folder with ``frame-XXXXXX.*`` files.
        intrinsics: Override ``camera-intrinsics.txt``.
        depth_scale: Stored depth units per meter, overriding the format's usual value.
        size_mismatch: Policy when color and depth differ in size (intrinsics then apply to the result size).
        invalid_poses: ``"raise"`` or ``"skip"`` for non-rigid poses; non-finite ones are always skipped.
        fps: Frame rate for timestamps (``index / fps``).
        color_intrinsics: The color camera, to register color to depth: an :class:`Intrinsics`;
            ``"auto"``: ``color-intrinsics.txt`` when present, else :data:`KINECT_RGB` when the depth camera is
            the 7-Scenes one, else none; ``"none"``: the color is already registered.
        color_translation: The color camera's offset from the depth camera in meters (a depth-camera point
            ``X`` is ``X + t`` in the color camera), registered through each frame's depth: a 3-tuple;
            ``"auto"``: :data:`KINECT_RGB_TRANSLATION` when the Kinect RGB camera is assumed (no
            ``color-intrinsics.txt``), else none; None: the cameras share their optical centre.

    Returns:
        The dataset. Frames with a pose but a missing color or depth image are skipped and reported.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"7-Scenes folder not found: {root}")
    numbered = sorted((int(m.group(1)), p) for p in root.iterdir() if (m := _POSE.match(p.name)) is not None)
    if not numbered:
        sequences = sorted(p.name for p in root.glob("seq-*") if p.is_dir())
        if sequences:
            raise DatasetError(f"{root} holds sequences {sequences}: open one sequence folder, e.g. {sequences[0]}")
        raise DatasetError(f"{root}: no frame-XXXXXX.pose.txt files")
    skipped: list[Skipped] = []
    located: list[tuple[int, Path, Path, Path]] = []
    for index, pose_path in numbered:
        stem = pose_path.name[: -len(".pose.txt")]
        color = next(
            (root / f"{stem}.color{e}" for e in (".jpg", ".png") if (root / f"{stem}.color{e}").is_file()),
            None,
        )
        depth = root / f"{stem}.depth.png"
        if color is None or not depth.is_file():
            missing = [f"{stem}.color.jpg/.png"] if color is None else []
            missing += [] if depth.is_file() else [depth.name]
            skipped.append(Skipped(str(pose_path), f"missing {', '.join(missing)}"))
            continue
        located.append((index, color, depth, pose_path))
    if not located:
        raise DatasetError(f"{root}: no frame has color, depth and pose files")
    notes: list[str] = []
    if intrinsics is None:
        color_w, color_h = image_size(located[0][1])
        depth_w, depth_h = image_size(located[0][2])
        w, h = (depth_w, depth_h) if size_mismatch == "resize_color" else (color_w, color_h)
        k_path = root / "camera-intrinsics.txt"
        if k_path.is_file():
            intrinsics = read_camera_intrinsics(k_path, w, h)
        else:
            intrinsics = Intrinsics(w, h, 585.0, 585.0, 320.0, 240.0)
            notes.append("no camera-intrinsics.txt: using the 7-Scenes values fx = fy = 585, cx = 320, cy = 240")
    color_k = _color_camera(root, color_intrinsics, intrinsics, image_size(located[0][1]), notes)
    kinect = color_k is not None and (color_k.fx, color_k.fy, color_k.cx, color_k.cy) == KINECT_RGB
    if isinstance(color_translation, str):
        if color_translation != "auto":
            raise ValueError(f"color_translation: expected a 3-tuple, 'auto' or None, got {color_translation!r}")
        translation = KINECT_RGB_TRANSLATION if kinect and not (root / "color-intrinsics.txt").is_file() else None
    else:
        translation = None if color_translation is None else check_translation(color_translation)
    if translation is not None and color_k is None:
        raise ValueError("color_translation: needs a color camera to register (color_intrinsics is 'none')")
    if translation is not None:
        notes.append(f"color registered through each frame's depth with the color camera offset t = {translation} m")
    records = records_from_pose_files(root, located, fps, skipped, invalid_poses)
    return Dataset(
        root,
        FORMAT,
        intrinsics,
        records,
        depth_scale=DEPTH_SCALE if depth_scale is None else float(depth_scale),
        invalid_depth=INVALID_DEPTH,
        size_mismatch=size_mismatch,
        skipped=skipped,
        notes=notes,
        color_intrinsics=color_k,
        color_translation=translation,
    )


def _color_camera(
    root: Path,
    choice: Intrinsics | str,
    depth_k: Intrinsics,
    color_size: tuple[int, int],
    notes: list[str],
) -> Intrinsics | None:
    """The color camera to register with (see :func:`read_sevenscenes`), or None; notes what was chosen."""
    if isinstance(choice, Intrinsics):
        return None if choice == depth_k else choice
    if choice == "none":
        return None
    if choice != "auto":
        raise ValueError(f"color_intrinsics: expected Intrinsics, 'auto' or 'none', got {choice!r}")
    w, h = color_size
    path = root / "color-intrinsics.txt"
    if path.is_file():
        color_k = read_camera_intrinsics(path, w, h)
        notes.append(f"color registered to depth with {path.name}")
        return None if color_k == depth_k else color_k
    depth_values = (depth_k.fx, depth_k.fy, depth_k.cx, depth_k.cy)
    if (depth_k.width, depth_k.height) == (640, 480) and (w, h) == (640, 480) and depth_values == SEVENSCENES_DEPTH:
        notes.append(
            "raw 7-Scenes frames: color registered to depth with the Kinect RGB camera fx = fy = 525, cx = 320, "
            "cy = 240 (pass color_intrinsics='none' if the color is already registered)"
        )
        return Intrinsics(w, h, *KINECT_RGB)
    return None
