"""Reading a saved run: its mapper for queries (no segmentation or image model), its dataset, its mapped camera poses."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from o2vmap.io.frame_selection import parse_frames
from o2vmap.io.run_folder import MANIFEST, RunFolderError, RunInfo, load_mapper, read_run_info

if TYPE_CHECKING:
    import os

    from o2vmap.datasets.base import Dataset
    from o2vmap.mapper import Mapper

_LOG = logging.getLogger(__name__)


class NoSegmenter:
    """Stands in for the segmenter of a run loaded only to answer queries (no segmentation model is built)."""

    name = "none"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Refuse: a loaded-for-queries mapper maps no new frames."""
        raise RuntimeError("this run was loaded for queries only; it cannot segment new frames")


def load_run_for_queries(run_dir: str | os.PathLike[str]) -> tuple[Mapper, RunInfo]:
    """Load a run's mapper for queries: no segmentation model, no image encoder, the field only when used.

    The embedder is the text side of the run's embedder
    (:func:`o2vmap.perception.registry.build_text_embedder`: the sentence model alone for ConSE and the oracle,
    with the encoded-query cache), and the field file is checked but built only when the mapper first uses it
    (rendering, field colors, the mesh: ``load_mapper(..., lazy_field=True)``). A text query of a loaded run so
    imports neither torch nor transformers.

    Args:
        run_dir: The run folder.

    Returns:
        ``(mapper, info)``; the mapper answers queries and renders views, and refuses to segment new frames or
        encode masks.

    Raises:
        o2vmap.io.run_folder.RunFolderError: A missing, corrupt or other-version run folder (a field that does not
            load raises when it is first used).
    """
    from o2vmap.config import MapperConfig
    from o2vmap.perception.registry import build_text_embedder

    info = read_run_info(run_dir)
    try:
        config = MapperConfig.from_dict(info.manifest["config"])
        used = (info.manifest.get("summary") or {}).get("embedder")
        embedder = build_text_embedder(config.perception.embedder, config.perception.embedders, used)
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise RunFolderError(f"{info.path / MANIFEST}: config: {exc}") from exc
    return load_mapper(Path(run_dir), segmenter=NoSegmenter(), embedder=embedder, lazy_field=True)


def open_run_dataset(info: RunInfo) -> Dataset:
    """The dataset a run was mapped from (path and format from its manifest), all frames.

    Raises:
        ValueError: The run records no dataset, or it is no longer where it was.
    """
    from o2vmap.datasets import load

    ds = info.run.get("dataset")
    if not ds:
        raise ValueError(f"{info.path}: the run records no dataset (use --pose FILE)")
    if not isinstance(ds, dict) or not isinstance(ds.get("path"), str):
        raise ValueError(f"{info.path}: manifest run.dataset is not an object with a path: {ds!r}")
    path = Path(ds["path"])
    if not path.exists():  # a folder, or a file (a ROS bag)
        raise ValueError(f"{info.path}: its dataset {path} is gone (use --pose FILE)")
    options = ds.get("options") or {}
    if not isinstance(options, dict):
        raise ValueError(f"{info.path}: manifest run.dataset.options is not an object: {options!r}")
    return load(path, format=ds.get("format"), **options)


def run_poses(info: RunInfo) -> tuple[np.ndarray, np.ndarray]:
    """Camera poses of the frames a run has mapped, read from its dataset (no image is read).

    The run's frame selection (``run.dataset.frames``) is applied and cut at its ``position`` (the frames mapped so
    far), so an interrupted or resumed run gives only frames that were mapped. This is the one place that reads
    them (the agent tools and the viewer both use it); every way it can fail is handled here.

    Args:
        info: The run's :class:`o2vmap.io.run_folder.RunInfo`.

    Returns:
        ``(poses, frames)``: float64 ``(F, 4, 4)`` camera-to-world poses and int64 ``(F,)`` their source frame
        numbers (the ``first_frame`` / ``last_frame`` of instances count in these). Both are empty, with a logged
        warning saying why, when the run records no dataset, the dataset is gone or unreadable, or the manifest's
        selection or position is malformed.
    """
    empty = np.zeros((0, 4, 4)), np.zeros(0, np.int64)
    run = getattr(info, "run", None) or {}
    try:
        dataset = open_run_dataset(info)
        ds = run.get("dataset") or {}
        selected = dataset[parse_frames(ds.get("frames"))]
        position = run.get("position", getattr(info, "frames_added", None))
        count = len(selected) if position is None else int(position)
        if count < 0:
            raise ValueError(f"{info.path}: manifest run.position is negative: {count}")
        poses = np.asarray(selected.poses, np.float64).reshape(-1, 4, 4)[:count]
        frames = np.asarray(selected.indices, np.int64).reshape(-1)[:count]
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OSError) as exc:
        _LOG.warning("no recorded camera poses: %s", exc)
        return empty
    return poses, frames
