"""Dataset readers, writers and the built-in simulator; every format is read once, at the edge.

``load(path)`` opens any supported folder (format detected from its contents) as a lazy :class:`Dataset` of
:class:`Frame` objects. The simulator lives in :mod:`o2vmap.datasets.sim` (needs the ``sim`` extra: pybullet).
"""

from __future__ import annotations

from o2vmap.datasets.base import Dataset, FrameRecord, GroundTruth, Skipped
from o2vmap.datasets.detect import FORMATS, detect_format, load
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.frame import Frame
from o2vmap.datasets.o2v import O2VWriter, read_o2v, write_o2v
from o2vmap.datasets.replica import read_replica
from o2vmap.datasets.scannet import read_scannet
from o2vmap.datasets.sevenscenes import read_sevenscenes
from o2vmap.datasets.tum import read_tum
from o2vmap.geometry import Intrinsics

__all__ = [
    "FORMATS",
    "Dataset",
    "DatasetError",
    "Frame",
    "FrameRecord",
    "GroundTruth",
    "Intrinsics",
    "O2VWriter",
    "Skipped",
    "detect_format",
    "load",
    "read_o2v",
    "read_replica",
    "read_scannet",
    "read_sevenscenes",
    "read_tum",
    "write_o2v",
]
