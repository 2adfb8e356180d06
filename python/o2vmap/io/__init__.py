"""Files of o2vmap: run folders (saved mappers), atomic writes, PLY exports, config files and overrides."""

from o2vmap.io.run_folder import RUN_FORMAT_VERSION, RunFolderError, RunInfo, load_mapper, read_run_info, save_mapper

__all__ = ["RUN_FORMAT_VERSION", "RunFolderError", "RunInfo", "load_mapper", "read_run_info", "save_mapper"]
