"""The lazy, indexable, sliceable dataset every reader returns."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import overload

import numpy as np

from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.frame import Frame
from o2vmap.datasets.images import (
    SIZE_MISMATCH_CHOICES,
    SizeMismatch,
    match_sizes,
    read_color,
    read_depth,
    read_instances,
)
from o2vmap.datasets.registration import register_color
from o2vmap.geometry import Intrinsics


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's data lives; images are read only when the frame is accessed."""

    index: int
    """Frame number in the source sequence."""
    timestamp: float
    """Capture time in seconds."""
    color: Path
    """Color image file."""
    depth: Path
    """Depth image file."""
    pose: np.ndarray
    """Validated (4, 4) camera-to-world pose, OpenCV camera convention."""
    instances: Path | None = None
    """Optional ground-truth instance image."""


@dataclass(frozen=True)
class Skipped:
    """A frame or pose the reader left out, and why."""

    source: str
    """The file (and line) it came from."""
    reason: str
    """Why it was left out."""


@dataclass
class GroundTruth:
    """Optional semantic ground truth of a scene (o2v ``gt/`` folder, simulator)."""

    objects: dict[int, dict[str, object]] = field(default_factory=dict)
    """Instance id -> attributes; at least ``{"class": name}``."""
    queries: list[dict[str, object]] = field(default_factory=list)
    """Text queries: ``{"text": ..., "classes": [...]}``."""

    def class_of(self, instance_id: int) -> str:
        """The class name of an instance id (KeyError naming the id when unknown)."""
        if instance_id not in self.objects:
            raise KeyError(f"instance id {instance_id} is not in gt/objects.json")
        return str(self.objects[instance_id]["class"])


class Dataset(Sequence[Frame]):
    """A sequence of RGB-D frames read lazily from disk.

    ``len(ds)``, ``ds[i]`` (a :class:`Frame`, negative indices allowed), ``ds[a:b:c]`` (a :class:`Dataset`
    view with its own frame list; the ground truth is shared) and iteration are supported. Poses are read and
    validated when the dataset is built; images when a frame is accessed.
    """

    def __init__(
        self,
        root: Path,
        format: str,
        intrinsics: Intrinsics,
        records: Sequence[FrameRecord],
        *,
        depth_scale: float,
        invalid_depth: Sequence[int] = (),
        size_mismatch: SizeMismatch = "reject",
        skipped: Sequence[Skipped] = (),
        notes: Sequence[str] = (),
        ground_truth: GroundTruth | None = None,
        color_intrinsics: Intrinsics | None = None,
        color_translation: tuple[float, float, float] | None = None,
    ) -> None:
        """Build a dataset from already-located frames (readers call this; users call ``load``).

        Args:
            root: The dataset folder.
            format: Format name (``"o2v"``, ``"replica"``, ...).
            intrinsics: Intrinsics of the frames as returned (after any resize).
            records: The frames, in order.
            depth_scale: Stored depth units per meter.
            invalid_depth: Stored depth values meaning "no measurement" besides 0.
            size_mismatch: Policy when color and depth differ in size.
            skipped: Frames or poses the reader left out, with reasons.
            notes: Other facts the reader wants to report (e.g. poses without images).
            ground_truth: Optional semantic ground truth.
            color_intrinsics: Intrinsics of an unregistered color camera: each color image is resampled onto
                the depth camera's pixel grid (:func:`o2vmap.datasets.registration.register_color`) so that
                frames come out registered, described by ``intrinsics``. None: color and depth are already
                registered.
            color_translation: With ``color_intrinsics``: the color camera's offset from the depth camera
                (meters; a depth-camera point ``X`` is ``X + t`` in the color camera), registered through each
                frame's depth. None: the cameras share their optical centre.
        """
        if size_mismatch not in SIZE_MISMATCH_CHOICES:
            raise ValueError(f"size_mismatch must be one of {SIZE_MISMATCH_CHOICES}, got {size_mismatch!r}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        self.root = Path(root)
        self.format = format
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self.invalid_depth = tuple(int(v) for v in invalid_depth)
        self.size_mismatch: SizeMismatch = size_mismatch
        self.skipped = list(skipped)
        self.notes = list(notes)
        self.ground_truth = ground_truth
        self.color_intrinsics = color_intrinsics
        self.color_translation = None if color_translation is None else tuple(float(x) for x in color_translation)
        self._records = list(records)

    def __len__(self) -> int:
        """Number of frames."""
        return len(self._records)

    @overload
    def __getitem__(self, item: int) -> Frame: ...

    @overload
    def __getitem__(self, item: slice) -> Dataset: ...

    def __getitem__(self, item: int | slice) -> Frame | Dataset:
        """A frame by position, or a sliced view of the dataset."""
        if isinstance(item, slice):
            view = object.__new__(Dataset)
            view.__dict__.update(self.__dict__)
            view._records = self._records[item]
            view.skipped = list(self.skipped)
            view.notes = list(self.notes)
            return view
        if isinstance(item, (int, np.integer)):
            n = len(self._records)
            i = int(item)
            if i < -n or i >= n:
                raise IndexError(f"frame position {i} out of range for a dataset of {n} frames")
            return self._load(self._records[i])
        raise TypeError(f"dataset indices must be integers or slices, not {type(item).__name__}")

    def __iter__(self) -> Iterator[Frame]:
        """Iterate over frames, loading each as it is reached."""
        for record in self._records:
            yield self._load(record)

    def __repr__(self) -> str:
        """Short description."""
        k = self.intrinsics
        return (
            f"Dataset(format={self.format!r}, root='{self.root}', frames={len(self)},"
            f" size={k.width}x{k.height},"
            f" skipped={len(self.skipped)})"
        )

    @property
    def records(self) -> list[FrameRecord]:
        """Where each frame's files are (a copy of the list)."""
        return list(self._records)

    @property
    def poses(self) -> np.ndarray:
        """All camera-to-world poses, float64 (N, 4, 4), without reading any image."""
        if not self._records:
            return np.zeros((0, 4, 4))
        return np.stack([r.pose for r in self._records])

    @property
    def indices(self) -> np.ndarray:
        """Source frame numbers, int64 (N,)."""
        return np.array([r.index for r in self._records], dtype=np.int64)

    @property
    def timestamps(self) -> np.ndarray:
        """Capture times in seconds, float64 (N,)."""
        return np.array([r.timestamp for r in self._records], dtype=np.float64)

    def report(self) -> str:
        """A human-readable account of what was read and what was left out (and why)."""
        lines = [repr(self)]
        lines += [f"  note: {n}" for n in self.notes]
        for s in self.skipped[:20]:
            lines.append(f"  skipped {s.source}: {s.reason}")
        if len(self.skipped) > 20:
            lines.append(f"  ... and {len(self.skipped) - 20} more skipped")
        return "\n".join(lines)

    def _load(self, record: FrameRecord) -> Frame:
        rgb = read_color(record.color)
        depth = read_depth(record.depth, self.depth_scale, self.invalid_depth)
        if self.color_intrinsics is not None:
            try:
                rgb = register_color(rgb, self.intrinsics, self.color_intrinsics, depth, self.color_translation)
            except ValueError as exc:
                raise DatasetError(f"{record.color}: {exc}") from None
        rgb, depth = match_sizes(rgb, depth, self.size_mismatch, f"{record.color} / {record.depth}")
        k = self.intrinsics
        if rgb.shape[:2] != (k.height, k.width):
            raise DatasetError(
                f"{record.color}: frame is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for"
                f" {k.width}x{k.height}"
            )
        instances = None
        if record.instances is not None:
            instances = read_instances(record.instances)
            if instances.shape != depth.shape:
                raise DatasetError(
                    f"{record.instances}: instance image is {instances.shape[1]}x{instances.shape[0]},"
                    f" expected {k.width}x{k.height}"
                )
        return Frame(
            rgb=rgb,
            depth=depth,
            pose=record.pose.copy(),
            intrinsics=k,
            index=record.index,
            timestamp=record.timestamp,
            instances=instances,
        )
