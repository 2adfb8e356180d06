"""Run folders: one folder per mapping run, saved atomically and loaded with version checks.

Layout (``RUN_DIR/``)::

    manifest.json           format name + version, generation, file names and SHA-256, mapper counters, run info
    config.json             the effective MapperConfig (for people; the manifest holds the copy that is loaded)
    map.gNNNNNN.o2vmap      the core VoxelMap (its own versioned, checksummed format: voxels, queues, instances)
    field.gNNNNNN.pt        the field trainer's state (``torch.save`` of :meth:`FieldTrainer.state_dict`)
    instances.json          the retrieval map's instance list (for people)
    stats.jsonl             per-frame stats, one JSON object a line (the manifest says how many lines are valid)

The objects own their state (:meth:`o2vmap.mapper.Mapper.state_dict` / :meth:`~o2vmap.mapper.Mapper.from_state`);
this module moves it to and from files: :func:`save_mapper` and :func:`load_mapper` are the API.

A save first removes the temporary files an interrupted save left (``.NAME.XXXX.tmp``), then writes the
generation's map and field files under new names, then the JSON files (each atomically: temporary file +
``os.replace``), then ``manifest.json`` last; only then are older generations deleted. The manifest is the commit
point: a crash at any moment leaves the previous manifest and the files it names intact.

A manifest is checked whole before anything it names is read: every field's type and range, and the file names,
which must be plain names of the expected pattern inside the folder (``map.g000003.o2vmap`` for generation 3), so a
manifest cannot make the loader read another folder's files or any other path.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import pickle
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from o2vmap.io.atomic import atomic_write_bytes, atomic_write_json, temporary_files, torch_bytes
from o2vmap.io.frame_selection import parse_frames

if TYPE_CHECKING:
    from o2vmap.mapper import Mapper

RUN_FORMAT = "o2vmap-run"
"""The ``format`` field of ``manifest.json``."""
RUN_FORMAT_VERSION = 1
"""The run folder format this code writes and reads."""
MANIFEST = "manifest.json"
STATS = "stats.jsonl"
FILE_PATTERNS: dict[str, re.Pattern[str]] = {
    "map": re.compile(r"map\.g(\d{6,})\.o2vmap"),
    "field": re.compile(r"field\.g(\d{6,})\.pt"),
}
"""The name each ``files`` key of a manifest must have (the group is the generation)."""
_JSON_FILES = (MANIFEST, "config.json", "instances.json", STATS)
_LOG = logging.getLogger(__name__)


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
        RunFolderError: No folder, no manifest, unreadable JSON, another format or version, a field of the wrong
            type or range, or a file name that is not a plain name of its pattern (the message names the key).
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
    except OSError as exc:
        raise RunFolderError(f"{path}: cannot read ({exc})") from exc
    return _check_manifest(manifest, root)


def read_stats(run_dir: str | os.PathLike[str], info: RunInfo | None = None) -> list[dict[str, Any]]:
    """The valid per-frame stats of a run (lines past the manifest's count, e.g. after a crash, are ignored).

    Raises:
        RunFolderError: Fewer lines than the manifest counts, or a line that is not a JSON object.
    """
    info = info or read_run_info(run_dir)
    path = Path(run_dir) / STATS
    if not path.is_file() or info.stats_lines == 0:
        return []
    lines = path.read_text(encoding="utf-8").splitlines()
    if len(lines) < info.stats_lines:
        raise RunFolderError(f"{path}: {len(lines)} lines, the manifest expects {info.stats_lines}")
    stats = []
    for number, line in enumerate(lines[: info.stats_lines], start=1):
        try:
            value = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RunFolderError(f"{path}: line {number}: not valid JSON ({exc})") from exc
        if not isinstance(value, dict):
            raise RunFolderError(f"{path}: line {number}: expected a JSON object, got {_short(value)}")
        stats.append(value)
    return stats


def remove_temporary_files(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete what interrupted saves left in a run folder: the temporary files of its atomic writes.

    Only temporaries of the run folder's own files (``.manifest.json.XXXX.tmp``, ``.map.g000003.o2vmap.XXXX.tmp``,
    ...) are removed; nothing else in the folder is touched. :func:`save_mapper` calls it before it writes.

    Args:
        run_dir: The run folder.

    Returns:
        The removed files.
    """
    removed = []
    for path, target in temporary_files(run_dir):
        if target in _JSON_FILES or any(p.fullmatch(target) for p in FILE_PATTERNS.values()):
            path.unlink(missing_ok=True)
            removed.append(path)
    if removed:
        _LOG.info("%s: removed %d temporary files of an interrupted save", run_dir, len(removed))
    return removed


def save_mapper(
    mapper: Mapper,
    run_dir: str | os.PathLike[str],
    run: dict[str, Any] | None = None,
    new_stats: list[dict[str, Any]] | None = None,
) -> RunInfo:
    """Save a mapper into a run folder (atomic; see the module docstring).

    The mapper's :meth:`~o2vmap.mapper.Mapper.state_dict` (pending background perception is integrated first) is
    written as the map and field files; the manifest holds its counters, the config and ``run``.

    Args:
        mapper: The mapper.
        run_dir: The run folder (created).
        run: Free-form JSON-able run info stored in the manifest (default: the previous manifest's); the keys
            o2vmap reads (``dataset``, ``classes``, ``intrinsics``, ``position``, ``total``) are checked.
        new_stats: Per-frame stats mapped since the last save, appended to ``stats.jsonl``.

    Returns:
        The new manifest's contents.

    Raises:
        RunFolderError: ``run`` has a known key of the wrong type (nothing is written then).
        OSError: A file cannot be written (the message names it); the previous save stays intact.
    """
    import o2vmap

    root = Path(run_dir)
    if run is not None:
        _check_run(run, root / MANIFEST)
    root.mkdir(parents=True, exist_ok=True)
    remove_temporary_files(root)
    previous: RunInfo | None = None
    if (root / MANIFEST).is_file():
        try:
            previous = read_run_info(root)
        except RunFolderError as exc:
            _LOG.warning("%s: the previous manifest is unreadable, starting at generation 1 (%s)", root, exc)
    generation = (previous.generation if previous else 0) + 1
    state = mapper.state_dict()
    blobs = {"map": bytes(state["map"])}
    if state["trainer"] is not None:
        blobs["field"] = torch_bytes(state["trainer"])
    files = {key: _file_name(key, generation) for key in blobs}
    for key, data in blobs.items():
        atomic_write_bytes(root / files[key], data)
    config = mapper.config.to_dict()
    atomic_write_json(root / "config.json", config)
    atomic_write_json(root / "instances.json", mapper.instances())
    stats_lines = _write_stats(root, previous.stats_lines if previous else 0, new_stats or [])
    manifest = {
        "format": RUN_FORMAT,
        "version": RUN_FORMAT_VERSION,
        "o2vmap_version": o2vmap.__version__,
        "generation": generation,
        "files": files,
        "sha256": {key: hashlib.sha256(data).hexdigest() for key, data in blobs.items()},
        "stats_lines": stats_lines,
        "state": {k: state[k] for k in ("frames_added", "semantic_frames", "totals", "schedule") if k in state},
        "summary": _json_safe(mapper.summary()),
        "config": config,
        "run": run if run is not None else (previous.run if previous else {}),
    }
    _check_manifest(manifest, root)  # what is written loads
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
    lazy_field: bool = False,
) -> tuple[Mapper, RunInfo]:
    """Load a mapper saved by :func:`save_mapper` (:meth:`~o2vmap.mapper.Mapper.from_state` of its files).

    Args:
        run_dir: The run folder.
        segmenter: Segmenter to inject (default: built from the saved config).
        embedder: Embedder to inject (default: built from the saved config).
        classes: Class names per ground-truth id (default: the run info's ``classes``, if any).
        lazy_field: Read and check the field file (its SHA-256) now, but unpickle it and build the field only
            when the mapper first uses it (:attr:`~o2vmap.mapper.Mapper.trainer`): text queries then never import
            torch. A field that does not load then raises at that first use instead of here.

    Returns:
        ``(mapper, info)``.

    Raises:
        RunFolderError: A malformed manifest, or a missing, truncated, corrupt or other-version file (the message
            names it).
    """
    from o2vmap.config import MapperConfig
    from o2vmap.mapper import Mapper, MapperStateError

    info = read_run_info(run_dir)
    root, manifest = info.path, info.manifest
    files, digests = manifest["files"], manifest["sha256"]
    try:
        config = MapperConfig.from_dict(manifest["config"])
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise RunFolderError(f"{root / MANIFEST}: config: {_first_line(exc)}") from exc
    if config.field.enabled != ("field" in files):
        has = "names a field file" if "field" in files else "names no field file"
        raise RunFolderError(f"{root / MANIFEST}: files: config.field.enabled is {config.field.enabled} but it {has}")
    data = {key: _read_checked(root, key, name, digests.get(key)) for key, name in files.items()}
    trainer_state: Any = None
    if "field" in data:
        field_bytes, field_path, device = data.pop("field"), root / files["field"], config.field.device

        def load_field() -> Any:
            return _load_field(field_bytes, field_path, device)

        if lazy_field:
            _check_field_archive(field_bytes, field_path)  # a broken file is still an error now, without torch
            trainer_state = load_field
        else:
            trainer_state = load_field()
    if classes is None:
        classes = {int(k): str(v) for k, v in info.run.get("classes", {}).items()}
    state = {"map": data["map"], "trainer": trainer_state, **manifest["state"]}
    try:
        mapper = Mapper.from_state(config, state, segmenter=segmenter, embedder=embedder, classes=classes)
    except MapperStateError as exc:
        if exc.key in ("map", "trainer"):
            what, name = ("map", files["map"]) if exc.key == "map" else ("field", files["field"])
            raise RunFolderError(f"{root / name}: cannot load the {what}: {_first_line(exc)}") from exc
        raise RunFolderError(f"{root / MANIFEST}: {_first_line(exc)}") from exc
    except (TypeError, ValueError) as exc:  # the saved config does not build a mapper (e.g. an unknown backend)
        raise RunFolderError(f"{root / MANIFEST}: config: {_first_line(exc)}") from exc
    return mapper, info


def _load_field(data: bytes, path: Path, device: str) -> Any:
    """The field trainer's state from the bytes of its file (``torch.load``, weights only)."""
    import io

    import torch

    try:
        return torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except Exception as exc:  # torch.load raises many kinds (UnpicklingError, RuntimeError, EOFError, ...)
        reason = _first_line(exc)
        if isinstance(exc, pickle.UnpicklingError):
            reason = "corrupt, or not a saved field state (the weights-only unpickler refused it)"
        raise RunFolderError(f"{path}: cannot load the field: {reason}") from exc


def _check_field_archive(data: bytes, path: Path) -> None:
    """The field file is a whole ``torch.save`` archive (a zip whose members' CRCs hold, with a ``data.pkl``)."""
    import io
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            bad = archive.testzip()
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise RunFolderError(f"{path}: cannot load the field: corrupt, or not a saved field state ({exc})") from exc
    if bad is not None or not any(name.endswith("/data.pkl") or name == "data.pkl" for name in names):
        what = f"member {bad} fails its CRC" if bad is not None else "no data.pkl"
        raise RunFolderError(f"{path}: cannot load the field: corrupt, or not a saved field state ({what})")


def _file_name(key: str, generation: int) -> str:
    """The name of a generation's ``map`` or ``field`` file."""
    return {"map": f"map.g{generation:06d}.o2vmap", "field": f"field.g{generation:06d}.pt"}[key]


def _read_checked(root: Path, key: str, name: str, digest: str | None) -> bytes:
    """The bytes of a file the manifest names (its name already checked), with its SHA-256 checked."""
    path = root / name
    if not path.is_file():
        raise RunFolderError(f"{path}: missing ({key} file named by {MANIFEST})")
    if path.resolve().parent != root.resolve():
        raise RunFolderError(f"{path}: links outside the run folder ({key} file named by {MANIFEST})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RunFolderError(f"{path}: cannot read the {key} file ({exc})") from exc
    if digest is not None and hashlib.sha256(data).hexdigest() != digest:
        raise RunFolderError(f"{path}: checksum mismatch (the {key} file is truncated or corrupted)")
    return data


# ---------------------------------------------------------------------------------------------- manifest checks


def _check_manifest(manifest: Any, root: Path) -> RunInfo:
    """Check every field of a manifest; the :class:`RunInfo` it describes."""
    where = root / MANIFEST
    if not isinstance(manifest, dict) or manifest.get("format") != RUN_FORMAT:
        raise RunFolderError(f"{where}: not an o2vmap run manifest (format != {RUN_FORMAT!r})")
    version = manifest.get("version")
    if version != RUN_FORMAT_VERSION or isinstance(version, bool):
        raise RunFolderError(
            f"{where}: run format version {version!r}, this o2vmap reads version {RUN_FORMAT_VERSION} "
            f"(written by o2vmap {manifest.get('o2vmap_version', '?')})"
        )
    for key in ("generation", "files", "sha256", "state", "config"):
        if key not in manifest:
            raise RunFolderError(f"{where}: missing key {key!r}")
    if "o2vmap_version" in manifest and not isinstance(manifest["o2vmap_version"], str):
        raise _wrong(where, "o2vmap_version", "a string", manifest["o2vmap_version"])
    generation = _integer(manifest, "generation", where, "generation", minimum=1)
    files = _check_files(manifest["files"], generation, where)
    digests = manifest["sha256"]
    if not isinstance(digests, dict):
        raise _wrong(where, "sha256", "an object", digests)
    for key, digest in digests.items():
        if key not in files:
            raise _wrong(where, f"sha256.{key}", f"a key of files ({', '.join(files)})", digest)
        if not isinstance(digest, str) or re.fullmatch(r"[0-9a-f]{64}", digest) is None:
            raise _wrong(where, f"sha256.{key}", "64 lowercase hex digits", digest)
    stats_lines = _integer(manifest, "stats_lines", where, "stats_lines", minimum=0, default=0)
    state = manifest["state"]
    if not isinstance(state, dict):
        raise _wrong(where, "state", "an object", state)
    frames_added = _integer(state, "frames_added", where, "state.frames_added", minimum=0)
    semantic = _integer(state, "semantic_frames", where, "state.semantic_frames", minimum=0, default=0)
    if semantic > frames_added:
        raise _wrong(where, "state.semantic_frames", f"at most state.frames_added ({frames_added})", semantic)
    totals = state.get("totals", {})
    if not isinstance(totals, dict) or not all(isinstance(k, str) and _is_finite(v) for k, v in totals.items()):
        raise _wrong(where, "state.totals", "an object of finite numbers (seconds per stage)", totals)
    if not isinstance(manifest["config"], dict):
        raise _wrong(where, "config", "an object", manifest["config"])
    if "summary" in manifest and not isinstance(manifest["summary"], dict):
        raise _wrong(where, "summary", "an object", manifest["summary"])
    run = manifest.get("run", {})
    _check_run(run, where)
    return RunInfo(
        path=root,
        generation=generation,
        frames_added=frames_added,
        stats_lines=stats_lines,
        run=dict(run),
        manifest=manifest,
    )


def _check_files(files: Any, generation: int, where: Path) -> dict[str, str]:
    """``files``: ``map`` (and ``field``) named as plain names of their pattern, of this generation."""
    if not isinstance(files, dict):
        raise _wrong(where, "files", "an object", files)
    if "map" not in files:
        raise RunFolderError(f"{where}: files.map: missing")
    for key, name in files.items():
        if key not in FILE_PATTERNS:
            raise RunFolderError(f"{where}: files.{key}: unknown file key (known: {', '.join(FILE_PATTERNS)})")
        if not isinstance(name, str):
            raise _wrong(where, f"files.{key}", "a file name", name)
        if name in ("", ".", "..") or "/" in name or "\\" in name or "\0" in name or os.path.isabs(name):
            raise RunFolderError(
                f"{where}: files.{key}: {_short(name)} is not a plain file name inside the run folder (no paths)"
            )
        match = FILE_PATTERNS[key].fullmatch(name)
        if match is None or int(match.group(1)) != generation:
            expected = f"{_file_name(key, generation)!r} (generation {generation})"
            raise _wrong(where, f"files.{key}", expected, name)
    return files


def _check_run(run: Any, where: Path) -> None:
    """The keys of the run info that o2vmap reads: ``dataset``, ``classes``, ``intrinsics``, ``position``, ``total``."""
    if not isinstance(run, dict):
        raise _wrong(where, "run", "an object", run)
    dataset = run.get("dataset")
    if dataset is not None:
        if not isinstance(dataset, dict) or not isinstance(dataset.get("path"), str):
            raise _wrong(where, "run.dataset", "null or an object with a 'path' string", dataset)
        for key in ("format", "frames"):
            if dataset.get(key) is not None and not isinstance(dataset[key], str):
                raise _wrong(where, f"run.dataset.{key}", "a string or null", dataset[key])
        try:
            parse_frames(dataset.get("frames"))
        except ValueError as exc:
            raise RunFolderError(f"{where}: run.dataset.frames: {exc}") from exc
    classes = run.get("classes", {})
    if not isinstance(classes, dict) or not all(
        isinstance(k, str) and re.fullmatch(r"-?\d+", k) and isinstance(v, str) for k, v in classes.items()
    ):
        raise _wrong(where, "run.classes", "an object of instance id -> class name", classes)
    intrinsics = run.get("intrinsics")
    if intrinsics is not None:
        ok = isinstance(intrinsics, dict) and all(_is_finite(intrinsics.get(k)) for k in ("fx", "fy", "cx", "cy"))
        ok = ok and all(
            isinstance(intrinsics.get(k), int) and not isinstance(intrinsics[k], bool) for k in ("width", "height")
        )
        if not ok or min(intrinsics["width"], intrinsics["height"], intrinsics["fx"], intrinsics["fy"]) <= 0:
            raise _wrong(
                where, "run.intrinsics", "width, height (integers > 0), fx, fy (> 0), cx, cy (finite)", intrinsics
            )
    position = _integer(run, "position", where, "run.position", minimum=0, default=None)
    total = _integer(run, "total", where, "run.total", minimum=0, default=None)
    if position is not None and total is not None and position > total:
        raise _wrong(where, "run.position", f"at most run.total ({total})", position)


def _integer(obj: dict[str, Any], key: str, where: Path, name: str, *, minimum: int, default: Any = ...) -> Any:
    """``obj[key]`` as an int >= ``minimum`` (``default`` when absent and given); RunFolderError naming ``name``."""
    if key not in obj:
        if default is ...:
            raise RunFolderError(f"{where}: {name}: missing")
        return default
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _wrong(where, name, f"an integer >= {minimum}", value)
    return value


def _wrong(where: Path, name: str, what: str, value: Any) -> RunFolderError:
    """``WHERE: NAME: expected WHAT, got VALUE``."""
    return RunFolderError(f"{where}: {name}: expected {what}, got {_short(value)}")


def _is_finite(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _first_line(exc: BaseException, limit: int = 200) -> str:
    """The first line of an exception's message, cut to ``limit`` characters (torch's run on for pages)."""
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(value: Any, limit: int = 80) -> str:
    """``repr`` of a value, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------- writing helpers


def _write_stats(root: Path, valid: int, new: list[dict[str, Any]]) -> int:
    """Keep the first ``valid`` lines of ``stats.jsonl`` (drop lines of an unfinished save), append ``new``."""
    path = root / STATS
    old: list[str] = path.read_text(encoding="utf-8").splitlines()[:valid] if path.is_file() and valid else []
    lines = old + [json.dumps(_json_safe(s)) for s in new]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("utf-8") if lines else b"")
    return len(lines)


def _json_safe(value: Any) -> Any:
    """Numbers, strings, lists and dicts only (numpy scalars and arrays converted; NaN kept as None)."""
    import numpy as np

    if isinstance(value, Mapping):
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
