"""A built-in RGB-D simulator with ground truth: pybullet (DIRECT, TinyRenderer, CPU), pybullet_data assets.

A :class:`Simulator` builds a named scene (:mod:`o2vmap.datasets.sim_scenes`) for a seed, moves the camera
along a smooth path and renders, per frame, RGB, metric depth (linearised exactly from the z-buffer), the
camera-to-world pose in the OpenCV convention and per-pixel instance ids from the segmentation buffer.
:func:`make_scene` writes it all as an o2v scene folder with ``gt/``. Same scene, seed, frame count and size
give the same files.

Conventions: world z is up. TinyRenderer samples each pixel half a pixel off the OpenGL pixel centre, in x and
in y (measured by fitting rendered depth to analytic depth; checked in ``tests/test_sim.py``), so
:func:`projection_matrix` compensates and pixel ``(u, v)`` sees exactly the ray ``K^-1 (u, v, 1)``.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

from o2vmap.datasets.frame import Frame
from o2vmap.datasets.o2v import O2VWriter
from o2vmap.datasets.sim_camera import FAR as FAR  # re-exported: the simulator's camera
from o2vmap.datasets.sim_camera import HORIZONTAL_FOV_DEG as HORIZONTAL_FOV_DEG
from o2vmap.datasets.sim_camera import NEAR as NEAR
from o2vmap.datasets.sim_camera import (
    camera_intrinsics,
    linearize_depth,
    projection_matrix,
)
from o2vmap.datasets.sim_scenes import SCENES, TABLE_LEG, TABLE_URDF, ObjectSpec, SceneSpec, TrajectorySpec
from o2vmap.geometry import look_at

DEPTH_SCALE = 5000.0
"""Depth PNG units per meter in the written scene folder (0.2 mm steps, 13.1 m range)."""
CLEARANCE = 0.25
"""Smallest distance (m) the camera path keeps from every object's AABB and from the walls."""
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _pybullet() -> tuple[ModuleType, str]:
    try:
        with _quiet():
            import pybullet
            import pybullet_data
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("the simulator needs pybullet: pip install 'o2vmap[sim]'") from exc
    return pybullet, pybullet_data.getDataPath()


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence pybullet's C-level prints (build banner, URDF warnings) on stdout/stderr."""
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def trajectory(spec: TrajectorySpec, frames: int, phase: float = 0.0) -> np.ndarray:
    """Camera-to-world poses along a scene's smooth closed path.

    Args:
        spec: The path.
        frames: Number of poses.
        phase: Start angle and wobble phase, radians (the seed's share of the path).

    Returns:
        float64 (frames, 4, 4), OpenCV camera convention.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    t = np.arange(frames) / max(frames, 1)
    theta = phase + math.radians(spec.arc) * t
    r = 1.0 + spec.radius_wobble * np.sin(2.0 * theta + phase)
    eyes = np.stack(
        [
            spec.center[0] + spec.radius[0] * r * np.cos(theta),
            spec.center[1] + spec.radius[1] * r * np.sin(theta),
            spec.height + spec.height_wobble * np.sin(3.0 * theta + 2.0 * phase),
        ],
        axis=1,
    )
    a = np.asarray(spec.target_wobble)
    targets = np.asarray(spec.target) + np.stack(
        [a[0] * np.sin(2.0 * theta + 1.0), a[1] * np.cos(3.0 * theta + phase), a[2] * np.sin(theta)], axis=1
    )
    return np.stack([look_at(e, g) for e, g in zip(eyes, targets, strict=True)])


@dataclass(frozen=True)
class SimObject:
    """A placed object: its instance id, class and pybullet bodies."""

    instance_id: int
    """Id in the instance images (1, 2, ...)."""
    cls: str
    """Class name."""
    asset: str
    """pybullet_data asset."""
    bodies: tuple[int, ...]
    """pybullet body ids (SDF files may hold several)."""
    aabb_min: tuple[float, float, float]
    """World AABB (pybullet's, over all links) lower corner."""
    aabb_max: tuple[float, float, float]
    """World AABB upper corner."""
    visual_margin: float = 0.0
    """Known reach of the visual mesh beyond the AABB, meters (see :class:`ObjectSpec`)."""

    def to_json(self) -> dict[str, object]:
        """The gt/objects.json entry."""
        return {
            "class": self.cls,
            "asset": self.asset,
            "aabb_min": [round(v, 6) for v in self.aabb_min],
            "aabb_max": [round(v, 6) for v in self.aabb_max],
            "visual_margin": self.visual_margin,
        }


class Simulator:
    """A built scene that renders frames; use as a context manager (or call :meth:`close`).

    Attributes:
        objects: The placed objects (instances ``1..N``, in the scene's order).
        room: The room's surfaces as instances ``N+1..`` (floor, walls, ceiling), empty when the scene leaves them
            unlabelled (:attr:`~o2vmap.datasets.sim_scenes.SceneSpec.room_classes` None).
    """

    def __init__(self, scene: str | SceneSpec, seed: int = 0, width: int = 160, height: int = 120) -> None:
        """Build the scene.

        Args:
            scene: A name from :data:`~o2vmap.datasets.sim_scenes.SCENES` or a spec.
            seed: Seeds object placement, yaw and the camera path's phase.
            width: Image width in pixels.
            height: Image height in pixels.

        Raises:
            KeyError: Unknown scene name (lists the known ones).
            RuntimeError: pybullet is not installed, or objects cannot be placed apart.
        """
        if isinstance(scene, str):
            if scene not in SCENES:
                raise KeyError(f"unknown scene {scene!r}; known scenes: {', '.join(SCENES)}")
            scene = SCENES[scene]
        if width < 8 or height < 8:
            raise ValueError(f"image size must be at least 8x8, got {width}x{height}")
        self.spec = scene
        self.seed = int(seed)
        self.intrinsics = camera_intrinsics(width, height)
        self._p, self._data = _pybullet()
        self._rng = np.random.default_rng(self.seed)
        self._tmp = tempfile.TemporaryDirectory(prefix="o2vmap-sim-")
        with _quiet():
            self._client = self._p.connect(self._p.DIRECT)
        try:
            self._p.setAdditionalSearchPath(self._data, physicsClientId=self._client)
            self._textures: dict[str, int] = {}
            room_bodies = self._build_room()
            self.objects: list[SimObject] = []
            for spec in scene.objects:
                self._place(spec)
            self.room = self._room_instances(room_bodies)
            labelled = self.objects + self.room
            lut = np.zeros(max(b for o in labelled for b in o.bodies) + 2, dtype=np.int32)
            for o in labelled:
                lut[np.asarray(o.bodies) + 1] = o.instance_id
            self._instance_lut = lut
            self.phase = float(self._rng.uniform(0.0, 2.0 * math.pi))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ building

    def _texture(self, name: str) -> int:
        if name not in self._textures:
            path = os.path.join(self._data, name)
            if not os.path.isfile(path):
                raise FileNotFoundError(f"pybullet_data texture not found: {path}")
            self._textures[name] = self._p.loadTexture(path, physicsClientId=self._client)
        return self._textures[name]

    def _box(
        self, center: tuple[float, float, float], half: tuple[float, float, float], texture: str, rgba: Any
    ) -> int:
        p, c = self._p, self._client
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
        body = p.createMultiBody(0, -1, visual, basePosition=center, physicsClientId=c)
        p.changeVisualShape(body, -1, textureUniqueId=self._texture(texture), physicsClientId=c)
        return body

    def _build_room(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Floor, ceiling and four walls as ``(body, part, lo, hi)``.

        ``part`` is 0 = floor, 1 = wall, 2 = ceiling; ``lo, hi`` the box's world AABB (the boxes are visual shapes
        only, so pybullet gives them none).
        """
        sx, sy, sz = (v / 2.0 for v in self.spec.room)
        t = 0.05
        white = [1.0, 1.0, 1.0, 1.0]
        wall = list(self.spec.wall_color)
        boxes = [
            ((0.0, 0.0, -t), (sx, sy, t), self.spec.floor_texture, white, 0),
            ((0.0, 0.0, 2 * sz + t), (sx, sy, t), self.spec.wall_texture, wall, 2),
            ((sx + t, 0.0, sz), (t, sy, sz), self.spec.wall_texture, wall, 1),
            ((-sx - t, 0.0, sz), (t, sy, sz), self.spec.wall_texture, wall, 1),
            ((0.0, sy + t, sz), (sx, t, sz), self.spec.wall_texture, wall, 1),
            ((0.0, -sy - t, sz), (sx, t, sz), self.spec.wall_texture, wall, 1),
        ]
        out = []
        for center, half, texture, rgba, part in boxes:
            body = self._box(center, half, texture, rgba)
            out.append((body, part, np.subtract(center, half), np.add(center, half)))
        return out

    def _room_instances(self, boxes: list[tuple[int, int, np.ndarray, np.ndarray]]) -> list[SimObject]:
        """The room's surfaces as instances numbered after the objects.

        The floor, then the walls, then the ceiling; none when the scene leaves them unlabelled.
        """
        names = self.spec.room_classes
        if names is None:
            return []
        out: list[SimObject] = []
        for body, part, lo, hi in sorted(boxes, key=lambda box: (box[1], box[0])):
            instance_id = len(self.objects) + len(out) + 1
            out.append(SimObject(instance_id, names[part], "room", (body,), tuple(lo.tolist()), tuple(hi.tolist())))
        return out

    def _load(self, spec: ObjectSpec, orientation: list[float]) -> tuple[int, ...]:
        p, c = self._p, self._client
        with _quiet():
            if spec.asset == "@table":
                path = Path(self._tmp.name) / "table.urdf"
                if not path.is_file():
                    legs = "".join(
                        TABLE_LEG.format(x=x, y=y, data=self._data) for x in (-0.65, 0.65) for y in (-0.4, 0.4)
                    )
                    path.write_text(TABLE_URDF.format(data=self._data, legs=legs))
                bodies: tuple[int, ...] = (
                    p.loadURDF(
                        str(path),
                        [0, 0, 0],
                        orientation,
                        useFixedBase=True,
                        globalScaling=spec.scale,
                        physicsClientId=c,
                    ),
                )
                table_texture = self._texture("table/table.png")
                for link in range(-1, p.getNumJoints(bodies[0], physicsClientId=c)):
                    p.changeVisualShape(bodies[0], link, textureUniqueId=table_texture, physicsClientId=c)
            elif spec.asset.endswith(".sdf"):
                bodies = tuple(p.loadSDF(spec.asset, globalScaling=spec.scale, physicsClientId=c))
                for b in bodies:
                    p.resetBasePositionAndOrientation(b, [0, 0, 0], orientation, physicsClientId=c)
            else:
                bodies = (
                    p.loadURDF(
                        spec.asset,
                        [0, 0, 0],
                        orientation,
                        useFixedBase=True,
                        globalScaling=spec.scale,
                        physicsClientId=c,
                    ),
                )
        if spec.color is not None:
            for b in bodies:
                for link in range(-1, p.getNumJoints(b, physicsClientId=c)):
                    p.changeVisualShape(b, link, rgbaColor=list(spec.color), physicsClientId=c)
        return bodies

    def _aabb(self, bodies: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        p, c = self._p, self._client
        lows, highs = [], []
        for b in bodies:
            for link in range(-1, p.getNumJoints(b, physicsClientId=c)):
                lo, hi = p.getAABB(b, link, physicsClientId=c)
                lows.append(lo)
                highs.append(hi)
        return np.min(lows, axis=0), np.max(highs, axis=0)

    def _move(self, bodies: tuple[int, ...], offset: np.ndarray) -> None:
        p, c = self._p, self._client
        for b in bodies:
            pos, orn = p.getBasePositionAndOrientation(b, physicsClientId=c)
            p.resetBasePositionAndOrientation(b, (np.asarray(pos) + offset).tolist(), orn, physicsClientId=c)

    def _place(self, spec: ObjectSpec) -> None:
        p = self._p
        yaw = float(self._rng.uniform(*spec.yaw))
        orientation = list(p.getQuaternionFromEuler([spec.roll, 0.0, yaw]))
        bodies = self._load(spec, orientation)
        lo, hi = self._aabb(bodies)
        center = (lo + hi) / 2.0
        half = (hi - lo) / 2.0
        if spec.on is None:
            x0, y0, x1, y1 = spec.region
            base_z = 0.0
        else:
            support = next((o for o in reversed(self.objects) if o.cls == spec.on), None)
            if support is None:
                raise RuntimeError(f"scene {self.spec.name!r}: {spec.cls!r} must stand on {spec.on!r}, placed later")
            smin, smax = np.asarray(support.aabb_min), np.asarray(support.aabb_max)
            fx0, fy0, fx1, fy1 = spec.region
            x0, x1 = smin[0] + fx0 * (smax[0] - smin[0]), smin[0] + fx1 * (smax[0] - smin[0])
            y0, y1 = smin[1] + fy0 * (smax[1] - smin[1]), smin[1] + fy1 * (smax[1] - smin[1])
            base_z = float(smax[2])
        same_level = [o for o in self.objects if abs(o.aabb_min[2] - base_z) < 0.02]
        for _ in range(200):
            xy = np.array([self._rng.uniform(x0, x1), self._rng.uniform(y0, y1)])
            if all(_apart(xy, half[:2], o) for o in same_level):
                break
        else:
            raise RuntimeError(f"scene {self.spec.name!r}: cannot place {spec.cls!r} apart from the others")
        offset = np.array([xy[0] - center[0], xy[1] - center[1], base_z + 0.001 - lo[2]])
        self._move(bodies, offset)
        lo, hi = self._aabb(bodies)
        self.objects.append(
            SimObject(
                len(self.objects) + 1,
                spec.cls,
                spec.asset,
                bodies,
                tuple(lo.tolist()),
                tuple(hi.tolist()),
                spec.visual_margin,
            )
        )

    # ------------------------------------------------------------------ rendering

    def poses(self, frames: int) -> np.ndarray:
        """The camera-to-world poses of a sequence of ``frames`` frames (OpenCV convention).

        Raises:
            RuntimeError: The path comes within :data:`CLEARANCE` of an object or a wall (a layout bug).
        """
        poses = trajectory(self.spec.trajectory, frames, self.phase)
        eyes = poses[:, :3, 3]
        for o in self.objects:
            lo, hi = np.asarray(o.aabb_min), np.asarray(o.aabb_max)
            gap = np.linalg.norm(np.maximum(lo - eyes, 0.0) + np.maximum(eyes - hi, 0.0), axis=1)
            if gap.min() < CLEARANCE:
                raise RuntimeError(
                    f"scene {self.spec.name!r}, seed {self.seed}: the camera passes {gap.min():.2f} m from"
                    f" the {o.cls!r} (instance {o.instance_id}); at least {CLEARANCE} m is required"
                )
        room = np.asarray(self.spec.room)
        inside = room[None, :] / 2.0 - np.abs(eyes - [0.0, 0.0, room[2] / 2.0])
        if inside.min() < CLEARANCE:
            raise RuntimeError(f"scene {self.spec.name!r}, seed {self.seed}: the camera path leaves the room")
        return poses

    def render(self, pose: np.ndarray, index: int = 0, timestamp: float = 0.0) -> Frame:
        """Render one frame from a camera-to-world pose.

        Args:
            pose: (4, 4) camera-to-world, OpenCV camera convention.
            index: Frame number to store.
            timestamp: Time to store, seconds.

        Returns:
            The frame, with ``instances`` (the room's surfaces numbered after the objects, or 0 when the scene
            leaves them unlabelled).
        """
        p, k = self._p, self.intrinsics
        pose = np.asarray(pose, dtype=np.float64)
        view = np.linalg.inv(pose @ _GL_FROM_CV)
        proj = projection_matrix(k)
        _, _, rgba, zbuffer, seg = p.getCameraImage(
            k.width,
            k.height,
            viewMatrix=view.T.reshape(-1).tolist(),
            projectionMatrix=proj.T.reshape(-1).tolist(),
            renderer=p.ER_TINY_RENDERER,
            lightDirection=[0.4, -0.3, 1.0],
            lightAmbientCoeff=0.55,
            lightDiffuseCoeff=0.5,
            lightSpecularCoeff=0.05,
            shadow=0,
            physicsClientId=self._client,
        )
        shape = (k.height, k.width)
        rgb = np.ascontiguousarray(np.reshape(np.asarray(rgba, dtype=np.uint8), (*shape, 4))[..., :3])
        zb = np.reshape(np.asarray(zbuffer, dtype=np.float64), shape)
        depth = linearize_depth(zb)
        depth[zb >= 1.0] = 0.0
        seg = np.reshape(np.asarray(seg, dtype=np.int64), shape)
        instances = self._instance_lut[np.clip(seg + 1, 0, len(self._instance_lut) - 1)]
        instances[(seg < -1) | (seg + 1 >= len(self._instance_lut))] = 0
        return Frame(rgb, depth.astype(np.float32), pose, k, index, timestamp, instances)

    def frames(self, count: int, fps: float = 30.0) -> Iterator[Frame]:
        """Render the scene's camera path as ``count`` frames."""
        for i, pose in enumerate(self.poses(count)):
            yield self.render(pose, i, i / fps)

    def objects_json(self) -> dict[int, dict[str, object]]:
        """gt/objects.json content: instance id -> class, asset (``"room"`` for its surfaces) and pybullet AABB."""
        return {o.instance_id: o.to_json() for o in self.objects + self.room}

    def queries_json(self) -> list[dict[str, object]]:
        """gt/queries.json content: the scene's queries whose classes are present."""
        present = {o.cls for o in self.objects}
        return [
            {"text": text, "classes": [c for c in classes if c in present]}
            for text, classes in self.spec.queries
            if any(c in present for c in classes)
        ]

    def close(self) -> None:
        """Disconnect from pybullet and remove temporary files."""
        if getattr(self, "_client", None) is not None:
            with contextlib.suppress(Exception):
                self._p.disconnect(physicsClientId=self._client)
            self._client = None
        self._tmp.cleanup()

    def __enter__(self) -> Simulator:
        """Enter the context."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Close the simulator."""
        self.close()


def _apart(xy: np.ndarray, half: np.ndarray, other: SimObject, gap: float = 0.05) -> bool:
    lo, hi = np.asarray(other.aabb_min[:2]), np.asarray(other.aabb_max[:2])
    return bool(np.any(xy + half + gap <= lo) or np.any(xy - half - gap >= hi))


def make_scene(
    out_dir: Path | str,
    scene: str,
    frames: int = 60,
    seed: int = 0,
    width: int = 160,
    height: int = 120,
    overwrite: bool = False,
    format: str = "o2v",
) -> Path:
    """Render a named scene into an o2v scene folder with ``gt/`` (instances, objects.json, queries.json).

    With ``format="nerfstudio"`` the folder is a nerfstudio one instead (``transforms.json``, see
    :func:`o2vmap.datasets.nerfstudio.write_nerfstudio`), with o2vmap's ``gt/`` beside it.

    ``gt/objects.json`` entries hold, besides ``class``: ``asset`` (the pybullet_data file), ``aabb_min`` and
    ``aabb_max`` (pybullet's world AABB over all links, meters) and ``visual_margin`` (see
    :class:`~o2vmap.datasets.sim_scenes.ObjectSpec`). Depth PNGs use ``depth_scale`` :data:`DEPTH_SCALE`.
    ``gt/vertices.ply``, ``gt/labels.txt`` and ``gt/classes.txt`` hold points on every object's surface with its
    class (:mod:`o2vmap.datasets.sim_gt3d`), for ``o2vmap eval-3d --protocol custom``.

    Args:
        out_dir: Folder to create.
        scene: Scene name.
        frames: Number of frames.
        seed: Seed (placement, path phase).
        width: Image width.
        height: Image height.
        overwrite: Replace an existing non-empty folder.
        format: ``"o2v"`` (an o2v scene folder) or ``"nerfstudio"``.

    Returns:
        The folder.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if format not in ("o2v", "nerfstudio"):
        raise ValueError(f"format: expected 'o2v' or 'nerfstudio', got {format!r}")
    if format == "nerfstudio":
        from o2vmap.datasets.nerfstudio import write_nerfstudio

        with Simulator(scene, seed, width, height) as sim:
            return write_nerfstudio(
                out_dir, sim.frames(frames), objects=sim.objects_json(), queries=sim.queries_json(), overwrite=overwrite
            )
    with Simulator(scene, seed, width, height) as sim:
        with O2VWriter(out_dir, sim.intrinsics, depth_scale=DEPTH_SCALE, overwrite=overwrite) as writer:
            for frame in sim.frames(frames):
                writer.write(frame)
            writer.close(sim.objects_json(), sim.queries_json())
        from o2vmap.datasets.sim_gt3d import write_sim_gt3d  # here: sim_gt3d imports this module

        write_sim_gt3d(sim, writer.root / "gt")
        return writer.root
