"""Run folders: one folder per mapping run, saved atomically and loaded with version checks.

Layout (``RUN_DIR/``)::

    manifest.json           format name + version, generation, file names and SHA-256, mapper state, run info
    config.json             the effective MapperConfig (for people; the manifest holds the copy that is loaded)
    map.gNNNNNN.o2vmap      the core VoxelMap (its own versioned, checksummed format: voxels, queues, instances)
    field.gNNNNNN.pt        torch state: field tables + decoders, Adam state, keyframe window, trainer counters
    instances.json          the retrieval map's instance list
    stats.jsonl             per-frame stats, one JSON object a line (the manifest says how many lines are valid)

A save writes the generation's map and field files under new names, then the JSON files (each atomically:
temporary file + ``os.replace``), then ``manifest.json`` last; only then are older generations deleted. The manifest
is the commit point: a crash at any moment leaves the previous manifest and the files it names intact.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from o2vmap.io.atomic import atomic_write_bytes, atomic_write_json, sha256_file, torch_bytes

if TYPE_CHECKING:
    from o2vmap.mapper import Mapper

RUN_FORMAT = "o2vmap-run"
"""The ``format`` field of ``manifest.json``."""
RUN_FORMAT_VERSION = 1
"""The run folder format this code writes and reads."""
MANIFEST = "manifest.json"
STATS = "stats.jsonl"


class RunFolderError(ValueError):
    """A run folder that is missing, incomplete, corrupt or of another format version (the message says which)."""


@dataclass
class RunInfo:
    """What a run folder's manifest says besides the mapper state."""

    path: Path
    """The run folder."""
    generation: int
    """Number of completed saves."""
    frames_added: int
    """Frames mapped when it was saved."""
    stats_lines: int
    """Valid lines of ``stats.jsonl``."""
    run: dict[str, Any] = field(default_factory=dict)
    """Free-form run info written by the caller (dataset path and format, frame selection, classes, ...)."""
    manifest: dict[str, Any] = field(default_factory=dict)
    """The whole manifest."""


def read_run_info(run_dir: str | os.PathLike[str]) -> RunInfo:
    """Read and check a run folder's manifest (not the map or field files).

    Args:
        run_dir: The run folder.

    Returns:
        The manifest's contents.

    Raises:
        RunFolderError: No folder, no manifest, unreadable JSON, another format or version.
    """
    root = Path(run_dir)
    if not root.is_dir():
        raise RunFolderError(f"run folder not found: {root}")
    path = root / MANIFEST
    if not path.is_file():
        raise RunFolderError(f"{root}: no {MANIFEST} (not a run folder, or its first save never finished)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != RUN_FORMAT:
        raise RunFolderError(f"{path}: not an o2vmap run manifest (format != {RUN_FORMAT!r})")
    version = manifest.get("version")
    if version != RUN_FORMAT_VERSION:
        raise RunFolderError(
            f"{path}: run format version {version!r}, this o2vmap reads version {RUN_FORMAT_VERSION} "
            f"(written by o2vmap {manifest.get('o2vmap_version', '?')})"
        )
    for key in ("generation", "files", "sha256", "state", "config"):
        if key not in manifest:
            raise RunFolderError(f"{path}: missing key {key!r}")
    state = manifest["state"]
    return RunInfo(
        path=root,
        generation=int(manifest["generation"]),
        frames_added=int(state.get("frames_added", 0)),
        stats_lines=int(manifest.get("stats_lines", 0)),
        run=dict(manifest.get("run", {})),
        manifest=manifest,
    )


def read_stats(run_dir: str | os.PathLike[str], info: RunInfo | None = None) -> list[dict[str, Any]]:
    """The valid per-frame stats of a run (lines past the manifest's count, e.g. after a crash, are ignored)."""
    info = info or read_run_info(run_dir)
    path = Path(run_dir) / STATS
    if not path.is_file() or info.stats_lines == 0:
        return []
    lines = path.read_text(encoding="utf-8").splitlines()
    if len(lines) < info.stats_lines:
        raise RunFolderError(f"{path}: {len(lines)} lines, the manifest expects {info.stats_lines}")
    return [json.loads(line) for line in lines[: info.stats_lines]]


def save_mapper(
    mapper: Mapper,
    run_dir: str | os.PathLike[str],
    run: dict[str, Any] | None = None,
    new_stats: list[dict[str, Any]] | None = None,
) -> RunInfo:
    """Save a mapper into a run folder (atomic; see the module docstring).

    Pending background perception is integrated first (:meth:`Mapper.flush`).

    Args:
        mapper: The mapper.
        run_dir: The run folder (created).
        run: Free-form JSON-able run info stored in the manifest (default: the previous manifest's).
        new_stats: Per-frame stats mapped since the last save, appended to ``stats.jsonl``.

    Returns:
        The new manifest's contents.
    """
    import o2vmap

    root = Path(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    previous: RunInfo | None = None
    if (root / MANIFEST).is_file():
        try:
            previous = read_run_info(root)
        except RunFolderError:
            previous = None
    mapper.flush()
    generation = (previous.generation if previous else 0) + 1
    files = {"map": f"map.g{generation:06d}.o2vmap"}
    with mapper._lock:
        atomic_write_bytes(root / files["map"], mapper.map.to_bytes())
        if mapper.trainer is not None:
            files["field"] = f"field.g{generation:06d}.pt"
            atomic_write_bytes(root / files["field"], torch_bytes(_trainer_state(mapper.trainer)))
        instances = mapper.instances()
        state = {
            "frames_added": int(mapper.frames_added),
            "semantic_frames": int(mapper.semantic_frames),
            "totals": {k: float(v) for k, v in mapper.totals.items()},
        }
    config = mapper.config.to_dict()
    atomic_write_json(root / "config.json", config)
    atomic_write_json(root / "instances.json", instances)
    stats_lines = _write_stats(root, previous.stats_lines if previous else 0, new_stats or [])
    manifest = {
        "format": RUN_FORMAT,
        "version": RUN_FORMAT_VERSION,
        "o2vmap_version": o2vmap.__version__,
        "generation": generation,
        "files": files,
        "sha256": {key: sha256_file(root / name) for key, name in files.items()},
        "stats_lines": stats_lines,
        "state": state,
        "summary": _json_safe(mapper.summary()),
        "config": config,
        "run": run if run is not None else (previous.run if previous else {}),
    }
    atomic_write_json(root / MANIFEST, manifest)
    keep = set(files.values())
    for path in list(root.glob("map.g*.o2vmap")) + list(root.glob("field.g*.pt")):
        if path.name not in keep:
            path.unlink(missing_ok=True)
    return read_run_info(root)


def load_mapper(
    run_dir: str | os.PathLike[str],
    *,
    segmenter: Any = None,
    embedder: Any = None,
    classes: dict[int, str] | None = None,
) -> tuple[Mapper, RunInfo]:
    """Load a mapper saved by :func:`save_mapper`.

    Args:
        run_dir: The run folder.
        segmenter: Segmenter to inject (default: built from the saved config).
        embedder: Embedder to inject (default: built from the saved config).
        classes: Class names per ground-truth id (default: the run info's ``classes``, if any).

    Returns:
        ``(mapper, info)``.

    Raises:
        RunFolderError: A missing, truncated, corrupt or other-version file (the message names it).
    """
    import torch

    from o2vmap import _core
    from o2vmap.config import MapperConfig
    from o2vmap.mapper import Mapper

    info = read_run_info(run_dir)
    root, manifest = info.path, info.manifest
    files, digests = manifest["files"], manifest["sha256"]
    for key, name in files.items():
        path = root / name
        if not path.is_file():
            raise RunFolderError(f"{path}: missing ({key} file named by {MANIFEST})")
        if key in digests and sha256_file(path) != digests[key]:
            raise RunFolderError(f"{path}: checksum mismatch (the {key} file is truncated or corrupted)")
    try:
        config = MapperConfig.from_dict(manifest["config"])
    except (TypeError, ValueError) as exc:
        raise RunFolderError(f"{root / MANIFEST}: config: {exc}") from exc
    try:
        voxel_map = _core.VoxelMap.load(str(root / files["map"]))
    except (_core.O2vFormatError, ValueError, OSError) as exc:
        raise RunFolderError(f"{root / files['map']}: cannot load the map: {exc}") from exc
    if classes is None:
        classes = {int(k): str(v) for k, v in info.run.get("classes", {}).items()}
    mapper = Mapper(config, segmenter=segmenter, embedder=embedder, classes=classes)
    dim = int(voxel_map.config.get("feature_dim", mapper.embedder.dim))
    if dim != int(mapper.embedder.dim):
        raise RunFolderError(
            f"{root / files['map']}: feature_dim {dim} differs from the embedder's {mapper.embedder.dim}"
        )
    mapper.map = voxel_map
    mapper.trainer = None
    if config.field.enabled:
        if "field" not in files:
            raise RunFolderError(f"{root / MANIFEST}: the config enables the field but no field file is saved")
        from o2vmap.field.trainer import FieldTrainer

        mapper.trainer = FieldTrainer(voxel_map, config.field)
        try:
            state = torch.load(root / files["field"], map_location=config.field.device, weights_only=True)
            _load_trainer_state(mapper.trainer, state)
        except (RuntimeError, KeyError, ValueError, OSError) as exc:
            raise RunFolderError(f"{root / files['field']}: cannot load the field: {exc}") from exc
    st = manifest["state"]
    mapper.frames_added = int(st["frames_added"])
    mapper.semantic_frames = int(st.get("semantic_frames", 0))
    mapper.totals = {k: float(v) for k, v in st.get("totals", {}).items()}
    return mapper, info


def _write_stats(root: Path, valid: int, new: list[dict[str, Any]]) -> int:
    """Keep the first ``valid`` lines of ``stats.jsonl`` (drop lines of an unfinished save), append ``new``."""
    path = root / STATS
    old: list[str] = path.read_text(encoding="utf-8").splitlines()[:valid] if path.is_file() and valid else []
    lines = old + [json.dumps(_json_safe(s)) for s in new]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("utf-8") if lines else b"")
    return len(lines)


def _json_safe(value: Any) -> Any:
    """Numbers, strings, lists and dicts only (numpy scalars and arrays converted; NaN kept as None)."""
    import math

    import numpy as np

    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return None if not math.isfinite(value) else value
    return value


def _trainer_state(trainer: Any) -> dict[str, Any]:
    import torch

    return {
        "field": trainer.field.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "table_optimizer": None if trainer.table_optimizer is None else trainer.table_optimizer.state_dict(),
        "grid_optimizer": None if trainer.grid_optimizer is None else trainer.grid_optimizer.state_dict(),
        "table_capacity": int(trainer.field.tables.capacity),
        "frames_seen": int(trainer.frames_seen),
        "total_iterations": int(trainer.total_iterations),
        "color_sum": [float(x) for x in trainer.color_sum],
        "color_count": int(trainer.color_count),
        "keyframes": [
            {
                **{
                    name: torch.from_numpy(getattr(kf, name).copy()) for name in ("pose", "K", "u", "v", "depth", "rgb")
                },
                "measured": -1 if kf.measured is None else int(kf.measured),
            }
            for kf in trainer.keyframes
        ],
    }


def _load_trainer_state(trainer: Any, state: dict[str, Any]) -> None:
    capacity = int(state["table_capacity"])
    trainer.field.tables.grow(capacity, trainer.optimizer)
    if trainer.field.tables.capacity != capacity:
        raise ValueError(f"table capacity {trainer.field.tables.capacity} != saved {capacity} (config differs?)")
    trainer.field.load_state_dict(state["field"])
    trainer.optimizer.load_state_dict(state["optimizer"])
    saved_rows = state.get("table_optimizer")
    if (saved_rows is None) != (trainer.table_optimizer is None):
        raise ValueError("field state: the saved table optimiser does not match optim.row_adam of the config")
    if saved_rows is not None:
        trainer.table_optimizer.load_state_dict(saved_rows)
    saved_grid = state.get("grid_optimizer")
    if (saved_grid is None) != (trainer.grid_optimizer is None):
        raise ValueError("field state: the saved color grid optimiser does not match color_grid.levels of the config")
    if saved_grid is not None:
        trainer.grid_optimizer.load_state_dict(saved_grid)
    trainer.frames_seen = int(state["frames_seen"])
    trainer.total_iterations = int(state["total_iterations"])
    # runs saved before the background color existed have no sums: the trainer then renders gray 0.5
    import numpy as np

    trainer.color_sum = np.asarray(state.get("color_sum", [0.0, 0.0, 0.0]), np.float64)
    trainer.color_count = int(state.get("color_count", 0))
    trainer.keyframes = [_keyframe(kf) for kf in state["keyframes"]]


def _keyframe(saved: dict[str, Any]) -> Any:
    """A trainer keyframe from its saved tensors (runs saved before hole rays have no ``measured``)."""
    from o2vmap.field.trainer import _Keyframe

    arrays = {k: v.numpy() for k, v in saved.items() if k != "measured"}
    measured = int(saved.get("measured", -1))
    return _Keyframe(**arrays, measured=None if measured < 0 else measured)
