"""Files of o2vmap: run folders (saved mappers), atomic writes, PLY exports, config files and overrides.

Run folders: :func:`save_mapper` / :func:`load_mapper` write and read a mapper's state
(:meth:`o2vmap.mapper.Mapper.state_dict`); :func:`load_run_for_queries` loads one without a segmentation model,
:func:`run_poses` gives the camera poses of the frames it mapped. The names below are imported on first use, so
importing one submodule (e.g. :mod:`o2vmap.io.ply`) loads no other.
"""

from __future__ import annotations

import importlib
from typing import Any

_HOMES = {
    "parse_frames": "o2vmap.io.frame_selection",
    "NoSegmenter": "o2vmap.io.run_access",
    "load_run_for_queries": "o2vmap.io.run_access",
    "open_run_dataset": "o2vmap.io.run_access",
    "run_poses": "o2vmap.io.run_access",
    "RUN_FORMAT_VERSION": "o2vmap.io.run_folder",
    "RunFolderError": "o2vmap.io.run_folder",
    "RunInfo": "o2vmap.io.run_folder",
    "load_mapper": "o2vmap.io.run_folder",
    "read_run_info": "o2vmap.io.run_folder",
    "read_stats": "o2vmap.io.run_folder",
    "remove_temporary_files": "o2vmap.io.run_folder",
    "save_mapper": "o2vmap.io.run_folder",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    """The run-folder API, imported from its module on first use."""
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'o2vmap.io' has no attribute {name!r}")


def __dir__() -> list[str]:
    """Module attributes, the lazily imported names included."""
    return sorted(set(globals()) | set(_HOMES))
