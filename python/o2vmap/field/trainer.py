"""Online optimisation of the field: a few Adam steps per frame on the new frame plus a keyframe window."""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from o2vmap.field.config import FieldConfig
from o2vmap.field.losses import mapping_loss
from o2vmap.field.model import NeuralField
from o2vmap.field.rendering import ImageRender, render, render_samples
from o2vmap.field.rows import RowAdam
from o2vmap.field.sampling import sample_rays
from o2vmap.geometry import camera_rays, check_intrinsics, check_pose, fill_depth_holes, valid_depth


@dataclass
class _Keyframe:
    """The frame being mapped: colors in [0, 1] and depth as flat float arrays over its valid-depth pixels, then its holes.

    The first ``measured`` pixels have measured depth; the rest (``sampling.hole_rays``) are pixels without a
    measurement, whose ``depth`` is the inpainted depth that guides their samples (never a loss target). Once
    mapped, a keyframe is kept as a :class:`_CompactKeyframe`.
    """

    pose: npt.NDArray[np.float64]
    K: npt.NDArray[np.float64]
    u: npt.NDArray[np.float32]
    v: npt.NDArray[np.float32]
    depth: npt.NDArray[np.float32]
    rgb: npt.NDArray[np.float32]
    measured: int | None = None
    """Number of leading pixels with measured depth (None: all of them)."""
    alloc: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]] | None = None
    """(u, v, depth) of the valid pixels on the allocation stride grid (dropped after allocation)."""

    @property
    def count(self) -> int:
        """Number of pixels the sampler draws from."""
        return int(self.depth.shape[0])

    def depth_target(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The measured depth of pixels ``idx``, NaN for hole pixels (no depth term)."""
        return _depth_target(self.depth[idx], idx, self.measured)

    def pixels(self, idx: npt.NDArray[np.int64]) -> tuple[np.ndarray, ...]:
        """``(u, v, depth, depth target, rgb)`` float32 of pixels ``idx`` (target NaN on holes)."""
        return self.u[idx], self.v[idx], self.depth[idx], self.depth_target(idx), self.rgb[idx]


@dataclass
class _CompactKeyframe:
    """A keyframe of the window, stored compactly: 9 bytes a pixel instead of 24, over at most ``keyframe_pixels``.

    Pixel coordinates are integers (uint16 up to 65535 pixels a side), colors given as uint8 stay uint8 (float
    colors are kept as float16), and depth is uint16 in steps of ``depth_step`` meters (``max depth / 65535``: at
    most 0.12 mm for the 8 m ``sampling.far``, so the decoded depth is within 0.06 mm of the measured one).
    :meth:`pixels` decodes to the float arrays the :class:`_Keyframe` it came from gives for the same pixels:
    coordinates and uint8 colors bit for bit (``uint8 / 255`` in float32, as :meth:`FieldTrainer._prepare`
    computes them), depth to half a step. The first ``measured`` pixels have measured depth, the rest are holes.
    """

    pose: npt.NDArray[np.float64]
    K: npt.NDArray[np.float64]
    u: npt.NDArray[np.unsignedinteger]
    v: npt.NDArray[np.unsignedinteger]
    depth: npt.NDArray[np.uint16]
    """Depth in units of :attr:`depth_step`."""
    depth_step: float
    """Meters per depth unit."""
    rgb: npt.NDArray[np.uint8] | npt.NDArray[np.float16]
    """uint8 colors (0..255), or float16 colors in [0, 1] when the frame's colors were floats."""
    measured: int | None = None
    """Number of leading pixels with measured depth (None: all of them)."""

    @property
    def count(self) -> int:
        """Number of pixels the sampler draws from."""
        return int(self.depth.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes held by the pixel arrays."""
        return int(self.u.nbytes + self.v.nbytes + self.depth.nbytes + self.rgb.nbytes)

    def depth_target(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        """The measured depth of pixels ``idx``, NaN for hole pixels (no depth term)."""
        return _depth_target(self._depth(idx), idx, self.measured)

    def pixels(self, idx: npt.NDArray[np.int64]) -> tuple[np.ndarray, ...]:
        """``(u, v, depth, depth target, rgb)`` float32 of pixels ``idx`` (target NaN on holes)."""
        depth = self._depth(idx)
        col = self.rgb[idx]
        rgb = col.astype(np.float32) / 255.0 if col.dtype == np.uint8 else col.astype(np.float32)
        return (
            self.u[idx].astype(np.float32),
            self.v[idx].astype(np.float32),
            depth,
            _depth_target(depth, idx, self.measured),
            rgb,
        )

    def _depth(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        return self.depth[idx].astype(np.float32) * np.float32(self.depth_step)

    @classmethod
    def from_frame(cls, kf: _Keyframe, keep: npt.NDArray[np.int64] | None = None) -> _CompactKeyframe:
        """The compact form of a frame's pixels ``keep`` (ascending; None: all of them)."""
        u, v, depth, rgb, measured = kf.u, kf.v, kf.depth, kf.rgb, kf.measured
        if keep is not None:
            if measured is not None:
                measured = int(np.searchsorted(keep, measured))  # kept pixels before the first hole
            u, v, depth, rgb = u[keep], v[keep], depth[keep], rgb[keep]
        return cls(
            pose=kf.pose,
            K=kf.K,
            u=_pixel_coordinates(u),
            v=_pixel_coordinates(v),
            **_quantized_depth(depth),
            rgb=_compact_colors(rgb),
            measured=measured,
        )


def _depth_target(depth: np.ndarray, idx: npt.NDArray[np.int64], measured: int | None) -> npt.NDArray[np.float32]:
    """``depth`` with NaN where ``idx`` is a hole pixel (at or past ``measured``)."""
    if measured is None:
        return depth
    return np.where(idx < measured, depth, np.float32(np.nan)).astype(np.float32)


def _pixel_coordinates(values: np.ndarray) -> np.ndarray:
    """Integer pixel coordinates (exact) in the smallest unsigned type that holds them."""
    top = float(values.max()) if values.size else 0.0
    dtype = np.uint16 if top <= np.iinfo(np.uint16).max else np.uint32
    out = values.astype(dtype)
    if not np.array_equal(out, values):
        raise ValueError("keyframe pixel coordinates: expected non-negative integers")
    return out


def _quantized_depth(depth: np.ndarray) -> dict[str, Any]:
    """``depth`` (positive meters) as uint16 steps of ``max / 65535`` meters: ``{"depth": ..., "depth_step": ...}``."""
    top = float(depth.max()) if depth.size else 0.0
    step = top / float(np.iinfo(np.uint16).max) if top > 0 else 1.0
    q = np.clip(np.rint(depth.astype(np.float64) / step), 0, np.iinfo(np.uint16).max).astype(np.uint16)
    return {"depth": q, "depth_step": step}


def _compact_colors(rgb: np.ndarray) -> np.ndarray:
    """Colors in [0, 1] as uint8 when they are ``k / 255`` in float32 (colors of uint8 frames), else float16."""
    q = np.clip(np.rint(rgb.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if np.array_equal(q.astype(np.float32) / 255.0, rgb):
        return q
    return rgb.astype(np.float16)


@dataclass
class StepStats:
    """What one :meth:`FieldTrainer.step` did."""

    frame_index: int
    """Index of this frame among the frames given to the trainer."""
    iterations: int
    """Adam steps run."""
    loss: float
    """Total loss of the last step."""
    depth_loss: float
    """Depth term of the last step (m^2)."""
    color_loss: float
    """Color term of the last step."""
    new_voxels: int
    """Base voxels allocated from this frame's depth."""
    keyframe: bool
    """Whether this frame became a keyframe."""
    seconds: float
    """Wall time of the step."""


def _frame_arrays(frame: object | None, rgb: object, depth: object, pose: object, K: object) -> tuple:
    """Take rgb, depth, pose, K from explicit arguments or from a frame object's attributes."""
    if frame is not None:
        rgb = frame.rgb if rgb is None else rgb
        depth = frame.depth if depth is None else depth
        pose = frame.pose if pose is None else pose
        if K is None:
            K = getattr(frame, "K", None)
            if K is None and getattr(frame, "intrinsics", None) is not None:
                intr = frame.intrinsics
                K = getattr(intr, "K", None)
                if K is None:
                    K = [[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]]
    for name, val in (("rgb", rgb), ("depth", depth), ("pose", pose), ("K", K)):
        if val is None:
            raise ValueError(f"{name}: missing (pass it or a frame with a '{name}' attribute)")
    return rgb, depth, pose, K


class FieldTrainer:
    """Maps a stream of posed RGB-D frames into a :class:`NeuralField` on a core ``VoxelMap``.

    Each :meth:`step` allocates the voxels where the frame's depth lands, grows the tables (Adam state carried
    over), then runs ``iters_per_frame`` Adam steps on M rays: ``current_fraction`` of them from the new
    frame, the
    rest from a window of keyframes (the newest plus random earlier ones). Pixels are drawn among those
    with valid depth and, with ``sampling.hole_rays``, among those without (color term only; their samples
    and voxels follow the inpainted depth). Every choice is seeded by ``config.seed`` and the frame index.

    Example:
        >>> trainer = FieldTrainer(VoxelMap(voxel_size=0.16), FieldConfig())  # doctest: +SKIP
        >>> stats = trainer.step(rgb=rgb, depth=depth, pose=pose, K=K)  # doctest: +SKIP
        >>> view = trainer.render(pose, K, 160, 120)  # doctest: +SKIP
    """

    def __init__(self, voxel_map: object, config: FieldConfig | None = None) -> None:
        """Create the field and its optimizer.

        Args:
            voxel_map: The core ``o2vmap._core.VoxelMap`` (shared with the rest of the mapper).
            config: Settings (defaults when None).
        """
        self.config = config or FieldConfig()
        self.voxel_map = voxel_map
        self.field = NeuralField(voxel_map, self.config)
        oc = self.config.optim
        decoder_params = [p for n, p in self.field.named_parameters() if not n.startswith(("tables.", "color_grid."))]
        self.table_optimizer: RowAdam | None = None
        self.grid_optimizer: RowAdam | None = None
        """Row-subset Adam of the color hash grid (None without a grid)."""
        if self.field.color_grid is not None:
            self.grid_optimizer = RowAdam(self.config.color_grid.lr)
        # torch's fused Adam kernel (CPU and CUDA): one pass over all parameters instead of a dozen small
        # operations per tensor (~6x less time for the decoders' 24 tensors on the CPU)
        fused = self.field.device.type in ("cpu", "cuda")
        if oc.row_adam:
            # tables: Adam on the rows each step touches; decoders: torch Adam
            self.table_optimizer = RowAdam(oc.lr_tables)
            self.optimizer = torch.optim.Adam(decoder_params, lr=oc.lr_decoders, fused=fused)
        else:
            self.optimizer = torch.optim.Adam(
                [
                    {"params": list(self.field.tables.parameters()), "lr": oc.lr_tables},
                    {"params": decoder_params, "lr": oc.lr_decoders},
                ],
                fused=fused,
            )
        self.keyframes: list[_CompactKeyframe] = []
        """The keyframe window, oldest first (compact: see :meth:`keyframe_bytes`)."""
        self.frames_seen = 0
        self.total_iterations = 0
        self.color_sum = np.zeros(3, np.float64)
        """Sum of the colors of every valid-depth pixel of the mapped frames (for :attr:`background_color`)."""
        self.color_count = 0
        """Number of those pixels."""

    def step(
        self,
        frame: object | None = None,
        *,
        rgb: npt.ArrayLike | None = None,
        depth: npt.ArrayLike | None = None,
        pose: npt.ArrayLike | None = None,
        K: npt.ArrayLike | None = None,
        iterations: int | None = None,
    ) -> StepStats:
        """Integrate one frame: allocate voxels, grow tables, run the Adam steps.

        Args:
            frame: Any object with ``rgb``, ``depth``, ``pose`` and ``K`` (or ``intrinsics`` with fx, fy,
            cx, cy)
                attributes; explicit keyword arrays override its attributes.
            rgb: ``(H, W, 3)`` uint8 (or float in [0, 1]) colors.
            depth: ``(H, W)`` float depth in meters, 0 / NaN = no measurement.
            pose: ``(4, 4)`` camera-to-world (OpenCV).
            K: ``(3, 3)`` intrinsics.
            iterations: Adam steps for this frame (default: ``first_frame_iters`` then ``iters_per_frame``).

        Returns:
            What the step did.
        """
        t0 = time.perf_counter()
        rgb, depth, pose, K = _frame_arrays(frame, rgb, depth, pose, K)
        kf = self._prepare(rgb, depth, pose, K)
        n_measured = kf.rgb.shape[0] if kf.measured is None else kf.measured
        self.color_sum += kf.rgb[:n_measured].sum(axis=0, dtype=np.float64)
        self.color_count += int(n_measured)
        oc = self.config.optim
        index = self.frames_seen
        new_vox = self._allocate(kf)
        self.field.sync_tables(None if self.table_optimizer is not None else self.optimizer)
        is_key = index % max(1, oc.keyframe_every) == 0
        if iterations is None:
            iterations = oc.first_frame_iters if index == 0 else oc.iters_per_frame
        stats = {"total": float("nan"), "depth": float("nan"), "color": float("nan")}
        rng = np.random.default_rng([self.config.seed, index])
        for it in range(int(iterations)):
            stats = self._iteration(kf, rng, seed=(self.config.seed * 1_000_003 + self.total_iterations) % 2**31)
            self.total_iterations += 1
            del it
        if is_key:
            self.keyframes.append(self._keep(kf, index))
            if len(self.keyframes) > oc.max_keyframes:
                self.keyframes.pop(0)
        self.frames_seen += 1
        return StepStats(
            frame_index=index,
            iterations=int(iterations),
            loss=stats["total"],
            depth_loss=stats["depth"],
            color_loss=stats["color"],
            new_voxels=new_vox,
            keyframe=is_key,
            seconds=time.perf_counter() - t0,
        )

    @property
    def background_color(self) -> npt.NDArray[np.float32]:
        """RGB in [0, 1] rendered behind the field.

        The mean color of the mapped pixels with ``render.background = 'mean'`` (gray 0.5 before any frame),
        black with ``'black'``.
        """
        if self.config.render.background == "black":
            return np.zeros(3, np.float32)
        if self.color_count == 0:
            return np.full(3, 0.5, np.float32)
        return (self.color_sum / self.color_count).astype(np.float32)

    def render(self, pose: npt.ArrayLike, K: npt.ArrayLike, width: int, height: int) -> ImageRender:
        """Render a view of the current field with :attr:`background_color` behind it.

        See :func:`o2vmap.field.rendering.render`.
        """
        return render(self.field, pose, K, width, height, self.config, background=self.background_color)

    # ---- state ----

    def state_dict(self) -> dict[str, Any]:
        """The trainer's whole state as plain data (tensors, lists, numbers), e.g. for ``torch.save``.

        Unlike torch's ``state_dict``, the tensors are copies: the state is a snapshot that later steps do not
        change (so it can be written while the trainer trains on). The voxel map the field is built on is not
        part of it (the map is saved beside it).

        Returns:
            ``field`` (the module's state dict: corner tables, color grid, decoders), ``optimizer``,
            ``table_optimizer`` and ``grid_optimizer`` (None when not used), ``table_capacity``, ``frames_seen``,
            ``total_iterations``, ``color_sum`` (3 floats), ``color_count`` and ``keyframes`` (one dict per
            keyframe window entry, its compact form: ``pose`` and ``K`` float64, ``u`` and ``v`` uint16 (uint32
            past 65535), ``depth`` uint16 in units of ``depth_step`` (a float, meters), ``rgb`` uint8 (float16 for
            float colors) tensors and ``measured``, -1 for all pixels). States saved before the compact form hold
            float32 ``u``, ``v``, ``depth``, ``rgb`` and no ``depth_step``; :meth:`load_state_dict` reads both.
        """
        return {
            "field": {name: t.detach().clone() for name, t in self.field.state_dict().items()},
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "table_optimizer": None if self.table_optimizer is None else self.table_optimizer.state_dict(),
            "grid_optimizer": None if self.grid_optimizer is None else self.grid_optimizer.state_dict(),
            "table_capacity": int(self.field.tables.capacity),
            "frames_seen": int(self.frames_seen),
            "total_iterations": int(self.total_iterations),
            "color_sum": [float(x) for x in self.color_sum],
            "color_count": int(self.color_count),
            "keyframes": [
                {
                    **{name: torch.from_numpy(np.array(getattr(kf, name))) for name in _KEYFRAME_ARRAYS},
                    "depth_step": float(kf.depth_step),
                    "measured": -1 if kf.measured is None else int(kf.measured),
                }
                for kf in self.keyframes
            ],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a state from :meth:`state_dict` (same config; the voxel map must be the saved one).

        Everything is checked (keys, types, shapes) before the trainer changes; then the tables grow to the saved
        capacity and the state is copied in, so one state can be loaded into several trainers. States saved before the background color or hole rays existed load with gray 0.5 and
        all keyframe pixels measured.

        Args:
            state: What :meth:`state_dict` returned (or its ``torch.load`` of a saved copy).

        Raises:
            ValueError: A missing key, a value of the wrong type, or a state that does not fit this trainer's
                config (table capacity, ``optim.row_adam``, ``color_grid.levels``, parameter shapes); the
                message names the key.
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"field state: expected a dict, got {type(state).__name__}")
        required = ("field", "optimizer", "table_capacity", "frames_seen", "total_iterations", "keyframes")
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(f"field state: missing {', '.join(map(repr, missing))}")
        capacity = _state_int(state, "table_capacity")
        frames_seen = _state_int(state, "frames_seen")
        total_iterations = _state_int(state, "total_iterations")
        color_count = _state_int(state, "color_count") if "color_count" in state else 0
        color_sum = np.asarray(state.get("color_sum", [0.0, 0.0, 0.0]), np.float64)
        if color_sum.shape != (3,) or not np.all(np.isfinite(color_sum)):
            raise ValueError(f"field state: 'color_sum': expected 3 finite numbers, got {state.get('color_sum')!r}")
        for key, used, what in (
            ("table_optimizer", self.table_optimizer, "table optimiser does not match optim.row_adam"),
            ("grid_optimizer", self.grid_optimizer, "color grid optimiser does not match color_grid.levels"),
        ):
            if (state.get(key) is None) != (used is None):
                raise ValueError(f"field state: {key!r}: the saved {what} of the config")
        keyframes = [_keyframe(saved, i) for i, saved in enumerate(_state_list(state, "keyframes"))]
        reach = self.field.tables.capacity  # the tables grow by doubling: the saved capacity must be on the way
        while reach < capacity:
            reach *= 2
        if reach != capacity:
            raise ValueError(
                f"field state: 'table_capacity': {capacity} saved, the config's tables grow to {reach} "
                "(tables.initial_capacity differs?)"
            )
        self._check_field_state(state["field"], capacity)
        self.field.tables.grow(capacity, self.optimizer)
        try:
            self.field.load_state_dict(state["field"])
            self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
            if self.table_optimizer is not None:
                self.table_optimizer.load_state_dict(state["table_optimizer"])
            if self.grid_optimizer is not None:
                self.grid_optimizer.load_state_dict(state["grid_optimizer"])
        except (RuntimeError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"field state: does not fit this field's config ({exc})") from exc
        self.frames_seen = frames_seen
        self.total_iterations = total_iterations
        self.color_sum = color_sum
        self.color_count = color_count
        self.keyframes = keyframes

    def _check_field_state(self, saved: Any, capacity: int) -> None:
        """The saved module state has this field's tensors, of its shapes once the tables hold ``capacity`` rows."""
        if not isinstance(saved, Mapping):
            raise ValueError(f"field state: 'field': expected a dict of tensors, got {type(saved).__name__}")
        own = self.field.state_dict()
        if set(saved) != set(own):
            missing, extra = sorted(set(own) - set(saved)), sorted(set(saved) - set(own))
            raise ValueError(
                f"field state: 'field': does not fit this field's config (missing {missing}, extra {extra})"
            )
        for name, tensor in own.items():
            shape = (
                (capacity, *tensor.shape[1:]) if name in ("tables.geometry", "tables.color") else tuple(tensor.shape)
            )
            value = saved[name]
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(shape):
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(f"field state: 'field': {name!r} does not fit this field's config: {got} != {shape}")

    # ---- internals ----

    def _prepare(self, rgb: object, depth: object, pose: object, K: object) -> _Keyframe:
        """Validate a frame and keep its valid-depth pixels (and its holes, with ``sampling.hole_rays``)."""
        T = check_pose(pose)
        Km = check_intrinsics(K)
        d = np.asarray(depth, dtype=np.float32)
        if d.ndim != 2 or d.size == 0:
            raise ValueError(f"depth: expected a non-empty (H, W) array, got shape {d.shape}")
        c = np.asarray(rgb)
        if c.shape != (*d.shape, 3):
            raise ValueError(f"rgb: expected shape {(*d.shape, 3)} to match depth, got {c.shape}")
        sc = self.config.sampling
        ok = np.isfinite(d) & (d > sc.near) & (d < sc.far)
        flat = np.flatnonzero(ok)
        if flat.size == 0:
            raise ValueError("depth: the frame has no valid depth pixel (empty frame)")
        stride = max(1, self.config.optim.allocate_stride)
        depth_used = d
        keep = ok
        n_measured: int | None = None
        if sc.hole_rays:
            filled = fill_depth_holes(d, stride=stride)
            hole = ~valid_depth(d) & (filled > sc.near) & (filled < sc.far)
            if hole.any():
                holes = np.flatnonzero(hole)
                n_measured = int(flat.size)
                flat = np.concatenate([flat, holes])
                depth_used = filled  # the measured depth where there is one, the inpainted depth in the holes
                keep = ok | hole
        v, u = np.divmod(flat, d.shape[1])
        # convert only the kept pixels (not the whole image) to float
        col = c.reshape(-1, 3)[flat]
        col = col.astype(np.float32) / 255.0 if c.dtype == np.uint8 else col.astype(np.float32)
        kf = _Keyframe(T, Km, u.astype(np.float32), v.astype(np.float32), depth_used.reshape(-1)[flat], col, n_measured)
        # the allocation subset: kept pixels on the stride grid, in row-major order
        gv, gu = np.nonzero(keep[::stride, ::stride])
        gv, gu = gv * stride, gu * stride
        kf.alloc = (gu.astype(np.float32), gv.astype(np.float32), depth_used[gv, gu])
        return kf

    def _keep(self, kf: _Keyframe, index: int) -> _CompactKeyframe:
        """The compact keyframe of a mapped frame: at most ``optim.keyframe_pixels`` of its pixels (seeded choice).

        The pixels are a uniform random subset (without replacement, in their order: measured ones, then holes)
        drawn by a generator of its own (seeded by ``config.seed`` and the frame index), so the batches' draws
        are not shifted by it.
        """
        limit = self.config.optim.keyframe_pixels
        keep = None
        if limit is not None and kf.count > limit:
            pick = np.random.default_rng([self.config.seed, index, 1]).choice(kf.count, size=int(limit), replace=False)
            keep = np.sort(pick)
        return _CompactKeyframe.from_frame(kf, keep)

    def keyframe_bytes(self) -> int:
        """Bytes held by the keyframe window's pixel arrays."""
        return sum(kf.nbytes for kf in self.keyframes)

    def _allocate(self, kf: _Keyframe) -> int:
        """Allocate base voxels at the back-projected depth (every allocate_stride-th pixel in u and v)."""
        if kf.alloc is not None and kf.alloc[0].size:
            gu, gv, depth = kf.alloc
        else:  # no valid pixel on the stride grid: use them all
            gu, gv, depth = kf.u, kf.v, kf.depth
        kf.alloc = None  # not needed once allocated (keyframes stay lean)
        o, dr = camera_rays(kf.pose, kf.K, gu, gv)  # validated by _prepare
        pts = o + dr * depth[:, None]
        origin = np.ascontiguousarray(kf.pose[:3, 3], dtype=np.float32)  # within a leaf budget, nearest first
        return int(self.voxel_map.allocate_points(np.ascontiguousarray(pts, dtype=np.float32), origin))

    def _batch(self, kf: _Keyframe, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """Draw M pixels from the current frame and the keyframe window.

        Returns:
            origins, directions, the depth guiding the samples, the depth target (NaN on holes), colors.
        """
        sc, oc = self.config.sampling, self.config.optim
        m = int(sc.num_rays)
        sources: list[tuple[_Keyframe | _CompactKeyframe, int]] = []
        if self.keyframes and oc.window > 0:
            m_cur = int(round(m * sc.current_fraction))
            n_win = min(oc.window, len(self.keyframes))
            picks = [len(self.keyframes) - 1]
            if n_win > 1 and len(self.keyframes) > 1:
                others = rng.choice(len(self.keyframes) - 1, size=n_win - 1, replace=False)
                picks += [int(i) for i in others]
            per = np.full(len(picks), (m - m_cur) // len(picks))
            per[: (m - m_cur) - per.sum()] += 1
            sources = [(kf, m_cur)] + [(self.keyframes[i], int(n)) for i, n in zip(picks, per, strict=True)]
        else:
            sources = [(kf, m)]
        orig, dirs, dep, target, col = [], [], [], [], []
        for src, n in sources:
            if n <= 0:
                continue
            idx = rng.integers(0, src.count, size=n)
            u, v, depth, depth_target, rgb = src.pixels(idx)
            o, d = camera_rays(src.pose, src.K, u, v)  # validated by _prepare
            orig.append(o)
            dirs.append(d)
            dep.append(depth)
            target.append(depth_target)
            col.append(rgb)
        return (
            np.concatenate(orig),
            np.concatenate(dirs),
            np.concatenate(dep),
            np.concatenate(target),
            np.concatenate(col),
        )

    def _iteration(self, kf: _Keyframe, rng: np.random.Generator, seed: int) -> dict[str, float]:
        """One Adam step on a fresh batch of rays."""
        sc = self.config.sampling
        origins, dirs, depth, target, color = self._batch(kf, rng)
        t_max = (depth + sc.truncation).astype(np.float32)
        t, valid = sample_rays(
            self.voxel_map,
            origins,
            dirs,
            t_max,
            depth,
            sc.n_stratified,
            sc.n_surface,
            sc.surface_band,
            seed=seed,
        )
        out = render_samples(
            self.field,
            torch.from_numpy(origins),
            torch.from_numpy(dirs),
            torch.from_numpy(t),
            torch.from_numpy(valid),
            color_min_weight=sc.color_min_weight,
            track_rows=self.table_optimizer is not None,
            track_grid=self.grid_optimizer is not None,
        )
        dev = self.field.device
        loss, parts = mapping_loss(
            out.depth,
            out.color,
            torch.from_numpy(target).to(dev),
            torch.from_numpy(color).to(dev),
            self.config.optim.lambda_color,
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.table_optimizer is not None and out.rows is not None:
            tables = self.field.tables
            self.table_optimizer.step(
                [tables.geometry, tables.color], out.rows.rows, out.rows.grads(tables.feature_dim)
            )
        grid = self.field.color_grid
        if self.grid_optimizer is not None and grid is not None and out.grid_rows is not None:
            self.grid_optimizer.step([grid.table], out.grid_rows.rows, [out.grid_rows.grad()])
        return parts


_KEYFRAME_ARRAYS = ("pose", "K", "u", "v", "depth", "rgb")
"""The arrays of a :class:`_Keyframe` that a trainer state holds (``alloc`` is dropped once allocated)."""


def _state_int(state: Mapping[str, Any], key: str) -> int:
    """``state[key]`` as a non-negative int (ValueError naming the key otherwise)."""
    value = state[key]
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 0:
        raise ValueError(f"field state: {key!r}: expected an integer >= 0, got {value!r}")
    return int(value)


def _state_list(state: Mapping[str, Any], key: str) -> list[Any]:
    """``state[key]`` as a list (ValueError naming the key otherwise)."""
    value = state[key]
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"field state: {key!r}: expected a list, got {type(value).__name__}")
    return list(value)


def _keyframe(saved: Any, position: int) -> _CompactKeyframe:
    """A keyframe from its saved tensors (copied), compact or of the float form saved before it.

    States saved before hole rays have no ``measured``; states saved before the compact form have float32 ``u``,
    ``v``, ``depth`` and ``rgb`` and no ``depth_step``: they are converted (every pixel kept).
    """
    where = f"field state: 'keyframes'[{position}]"
    if not isinstance(saved, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(saved).__name__}")
    arrays: dict[str, np.ndarray] = {}
    for name in _KEYFRAME_ARRAYS:
        value = saved.get(name)
        if not isinstance(value, (torch.Tensor, np.ndarray)):
            raise ValueError(f"{where}: {name!r}: expected an array, got {type(value).__name__}")
        arrays[name] = value.detach().cpu().numpy().copy() if isinstance(value, torch.Tensor) else np.array(value)
    n = arrays["u"].shape[0] if arrays["u"].ndim == 1 else -1
    shapes_ok = (
        arrays["pose"].shape == (4, 4)
        and arrays["K"].shape == (3, 3)
        and n >= 0
        and all(arrays[k].shape == (n,) for k in ("v", "depth"))
        and arrays["rgb"].shape == (n, 3)
    )
    if not shapes_ok:
        raise ValueError(f"{where}: array shapes disagree ({ {k: a.shape for k, a in arrays.items()} })")
    measured = saved.get("measured", -1)
    if isinstance(measured, torch.Tensor):
        measured = measured.item()
    if isinstance(measured, bool) or not isinstance(measured, (int, np.integer)) or not -1 <= int(measured) <= n:
        raise ValueError(f"{where}: 'measured': expected -1 or a pixel count in [0, {n}], got {measured!r}")
    measured = None if int(measured) < 0 else int(measured)
    pose, K = arrays["pose"].astype(np.float64), arrays["K"].astype(np.float64)
    if "depth_step" not in saved:  # the float form
        floats = {k: arrays[k].astype(np.float32) for k in ("u", "v", "depth", "rgb")}
        try:
            return _CompactKeyframe.from_frame(_Keyframe(pose, K, **floats, measured=measured))
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc
    step = saved["depth_step"]
    if isinstance(step, torch.Tensor) and step.numel() == 1:
        step = step.item()
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not (np.isfinite(step) and step > 0):
        raise ValueError(f"{where}: 'depth_step': expected a positive number of meters, got {step!r}")
    dtypes = {"u": ("uint16", "uint32"), "v": ("uint16", "uint32"), "depth": ("uint16",), "rgb": ("uint8", "float16")}
    for name, allowed in dtypes.items():
        if arrays[name].dtype.name not in allowed:
            raise ValueError(f"{where}: {name!r}: expected dtype {' or '.join(allowed)}, got {arrays[name].dtype}")
    return _CompactKeyframe(
        pose=pose,
        K=K,
        u=arrays["u"],
        v=arrays["v"],
        depth=arrays["depth"],
        depth_step=float(step),
        rgb=arrays["rgb"],
        measured=measured,
    )
