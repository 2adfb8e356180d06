"""Log a mapping run to rerun (``o2vmap map --rerun`` / ``--rerun-save FILE.rrd``); the only module importing rerun.

Entities (timeline ``frame``: the position of the frame in the run's selection)::

    world                      view coordinates (up axis from the run's poses, :meth:`RerunLogger.set_up`), static
    world/camera               camera-to-world transform of each frame
    world/camera/image         pinhole intrinsics (OpenCV camera: x right, y down, z forward)
    world/camera/image/rgb     the color image
    world/camera/image/depth   the depth image (meters)
    world/map/points           leaf voxel centers colored by the field (every ``map_every`` frames, and the last)
    world/instances            the retrieval map's instance boxes (same cadence)
    stats/...                  per-frame scalars: seconds per stage, leaves, instances
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from o2vmap.viz.scene_data import estimate_up, height_colors

RERUN_EXTRA = "pip install 'o2vmap[rerun]'"
"""How to install rerun (named in the error when it is missing)."""
APPLICATION_ID = "o2vmap"
"""The rerun application id of mapping runs."""

UP_FRAMES = 100
"""Camera poses averaged for the world's up axis (the first ones of the run, or all when fewer)."""
_UP_COORDINATES = {
    (0, 1.0): "RIGHT_HAND_X_UP",
    (0, -1.0): "RIGHT_HAND_X_DOWN",
    (1, 1.0): "RIGHT_HAND_Y_UP",
    (1, -1.0): "RIGHT_HAND_Y_DOWN",
    (2, 1.0): "RIGHT_HAND_Z_UP",
    (2, -1.0): "RIGHT_HAND_Z_DOWN",
}


def up_coordinates(poses: Any, max_frames: int = UP_FRAMES) -> tuple[np.ndarray, str]:
    """The world's up axis from camera poses and the name of its rerun ``ViewCoordinates``.

    Args:
        poses: ``(F, 4, 4)`` camera-to-world poses (OpenCV camera); the first ``max_frames`` are averaged
            (:func:`o2vmap.viz.scene_data.estimate_up`), so one tilted first camera does not decide.
        max_frames: Most poses used.

    Returns:
        ``(up, name)``: a unit axis vector (+z without poses) and e.g. ``"RIGHT_HAND_Z_UP"``.
    """
    p = np.asarray(poses, np.float64).reshape(-1, 4, 4)[: max(1, int(max_frames))]
    up = estimate_up(p)
    axis = int(np.argmax(np.abs(up)))
    return up, _UP_COORDINATES[(axis, float(np.sign(up[axis])))]


def import_rerun(option: str) -> Any:
    """Import rerun, or fail with a clear message naming ``option`` and the extra to install.

    Raises:
        RuntimeError: rerun-sdk is not installed.
    """
    try:
        import rerun
    except ImportError as exc:
        raise RuntimeError(f"{option}: rerun-sdk is not installed ({RERUN_EXTRA})") from exc
    return rerun


class RerunLogger:
    """Streams a run's frames, growing map and instances to a rerun viewer and/or an ``.rrd`` file."""

    def __init__(
        self,
        *,
        spawn: bool = False,
        save: str | os.PathLike[str] | None = None,
        map_every: int = 5,
        recording_name: str | None = None,
    ) -> None:
        """Open the recording.

        Args:
            spawn: Start a rerun viewer and stream to it.
            save: Write the recording to this ``.rrd`` file (replaced if it exists).
            map_every: Log the map points and boxes every this many frames (the caller logs the last one).
            recording_name: Name shown in the viewer (e.g. the run folder).

        Raises:
            RuntimeError: rerun-sdk is not installed (the message names the extra).
            ValueError: Neither ``spawn`` nor ``save``, ``map_every`` < 1, or ``save`` not ending in ``.rrd``.
        """
        option = "--rerun" if spawn or save is None else "--rerun-save"
        rr = import_rerun(option)
        if not spawn and save is None:
            raise ValueError("RerunLogger: pass spawn=True (--rerun) or a file to save (--rerun-save)")
        if map_every < 1:
            raise ValueError(f"--rerun-every: expected >= 1, got {map_every}")
        if save is not None and Path(save).suffix.lower() != ".rrd":
            raise ValueError(f"--rerun-save: expected a .rrd file, got {save}")
        self._rr = rr
        self.map_every = int(map_every)
        self.save_path = None if save is None else Path(save)
        self.rec = rr.RecordingStream(APPLICATION_ID)
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
        if spawn and self.save_path is not None:
            self.rec.spawn(connect=False)
            self.rec.set_sinks(rr.GrpcSink(), rr.FileSink(str(self.save_path)))
        elif spawn:
            self.rec.spawn()
        else:
            self.rec.save(str(self.save_path))
        if recording_name:
            self.rec.send_recording_name(recording_name)
        self._up = np.array([0.0, 0.0, 1.0])
        self._world_logged = False
        self._last_map_position = -1
        self._closed = False

    def set_up(self, poses: Any) -> None:
        """Log the world's up axis from the run's camera poses (:func:`up_coordinates`), once, before any frame.

        Without this call the first logged frame's pose alone decides.

        Args:
            poses: ``(F, 4, 4)`` camera-to-world poses of the run's frames (e.g. its dataset's selection).
        """
        if self._world_logged:
            return
        self._up, name = up_coordinates(poses)
        self.rec.log("world", getattr(self._rr.ViewCoordinates, name), static=True)
        self._world_logged = True

    def log_frame(self, position: int, frame: Any, mapper: Any, stats: dict[str, Any]) -> None:
        """Log one mapped frame: images, camera, stats, and the map every ``map_every`` frames.

        Args:
            position: The frame's position in the run (the ``frame`` timeline).
            frame: The :class:`o2vmap.datasets.Frame` just mapped.
            mapper: The mapper (its map is read).
            stats: What :meth:`o2vmap.mapper.Mapper.add_frame` returned.
        """
        rr, rec = self._rr, self.rec
        rec.set_time("frame", sequence=int(position))
        if not self._world_logged:
            self.set_up(np.asarray(frame.pose)[None])
        pose = np.asarray(frame.pose, np.float64)
        rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=frame.intrinsics.matrix(),
                width=frame.width,
                height=frame.height,
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
        )
        rec.log("world/camera/image/rgb", rr.Image(frame.rgb))
        rec.log("world/camera/image/depth", rr.DepthImage(frame.depth, meter=1.0))
        for stage, seconds in stats.get("seconds", {}).items():
            rec.log(f"stats/seconds/{stage}", rr.Scalars(float(seconds)))
        for key in ("leaves", "instances"):
            if key in stats:
                rec.log(f"stats/{key}", rr.Scalars(float(stats[key])))
        if position % self.map_every == 0:
            self.log_map(position, mapper)

    def log_map(self, position: int, mapper: Any) -> None:
        """Log the map's leaf points and instance boxes at ``position`` (once per position).

        Points, colors (the field's; gray by height without a field) and boxes come from one
        :meth:`o2vmap.mapper.Mapper.leaf_snapshot`, so they agree even while another thread maps.
        """
        if position == self._last_map_position:
            return
        rr, rec = self._rr, self.rec
        rec.set_time("frame", sequence=int(position))
        snap = mapper.leaf_snapshot(colors=True)
        centers, table = snap.centers, snap.instances
        colors = snap.colors if snap.colors is not None else height_colors(centers, self._up)
        rec.log("world/map/points", rr.Points3D(centers, colors=colors, radii=0.5 * snap.sizes))
        lo = np.asarray(table["extent_min"], np.float32).reshape(-1, 3)
        hi = np.asarray(table["extent_max"], np.float32).reshape(-1, 3)
        labels = [f"#{int(i)}" for i in np.asarray(table["ids"]).tolist()]
        rec.log("world/instances", rr.Boxes3D(mins=lo, sizes=hi - lo, labels=labels))
        self._last_map_position = position

    def close(self) -> None:
        """Flush everything to the sinks and close them (a second call does nothing)."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()
