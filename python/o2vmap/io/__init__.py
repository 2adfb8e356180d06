"""Files of o2vmap: run folders (saved mappers), atomic writes, PLY exports, config files and overrides.

Run folders: :func:`save_mapper` / :func:`load_mapper` write and read a mapper's state
(:meth:`o2vmap.mapper.Mapper.state_dict`); :func:`load_run_for_queries` loads one without a segmentation model,
:func:`run_poses` gives the camera poses of the frames it mapped.
"""

from o2vmap.io.frame_selection import parse_frames
from o2vmap.io.run_access import NoSegmenter, load_run_for_queries, open_run_dataset, run_poses
from o2vmap.io.run_folder import (
    RUN_FORMAT_VERSION,
    RunFolderError,
    RunInfo,
    load_mapper,
    read_run_info,
    read_stats,
    remove_temporary_files,
    save_mapper,
)

__all__ = [
    "RUN_FORMAT_VERSION",
    "NoSegmenter",
    "RunFolderError",
    "RunInfo",
    "load_mapper",
    "load_run_for_queries",
    "open_run_dataset",
    "parse_frames",
    "read_run_info",
    "read_stats",
    "remove_temporary_files",
    "run_poses",
    "save_mapper",
]
