"""o2vmap: online open-vocabulary 3D mapping on a sparse voxel map.

What a user needs is importable from here::

    from o2vmap import Mapper, MapperConfig, load

    frames = load("path/to/scene")              # a dataset of Frames (o2v, Replica, ScanNet, TUM, 7-Scenes)
    mapper = Mapper(MapperConfig.preset("cpu"))
    for frame in frames:
        mapper.add_frame(frame)
    hits = mapper.query("teddy bear")

Names are imported on first use (module ``__getattr__``), so ``import o2vmap`` stays cheap: it loads neither torch
nor the Rust core until a name that needs them is used. The Rust core itself is :mod:`o2vmap._core`; the command
line is ``o2vmap`` (:mod:`o2vmap.cli`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from o2vmap.config import CoreConfig, MapperConfig, PerceptionConfig, QueryConfig
    from o2vmap.datasets import Dataset, DatasetError, Frame, Intrinsics, load
    from o2vmap.field.config import FieldConfig
    from o2vmap.io import RunFolderError, load_mapper, save_mapper
    from o2vmap.mapper import Mapper
    from o2vmap.semantic.queries import InstanceHit

_WHERE: dict[str, str] = {
    "CoreConfig": "o2vmap.config",
    "Dataset": "o2vmap.datasets",
    "DatasetError": "o2vmap.datasets",
    "FieldConfig": "o2vmap.field.config",
    "Frame": "o2vmap.datasets",
    "InstanceHit": "o2vmap.semantic.queries",
    "Intrinsics": "o2vmap.datasets",
    "Mapper": "o2vmap.mapper",
    "MapperConfig": "o2vmap.config",
    "PerceptionConfig": "o2vmap.config",
    "QueryConfig": "o2vmap.config",
    "RunFolderError": "o2vmap.io",
    "load": "o2vmap.datasets",
    "load_mapper": "o2vmap.io",
    "save_mapper": "o2vmap.io",
}
"""Where each public name lives."""

__all__ = [
    "CoreConfig",
    "Dataset",
    "DatasetError",
    "FieldConfig",
    "Frame",
    "InstanceHit",
    "Intrinsics",
    "Mapper",
    "MapperConfig",
    "PerceptionConfig",
    "QueryConfig",
    "RunFolderError",
    "__version__",
    "load",
    "load_mapper",
    "save_mapper",
]


def __getattr__(name: str) -> Any:
    """Import a public name on first use."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'o2vmap' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names and the loaded submodules."""
    return sorted(set(globals()) | set(_WHERE))
