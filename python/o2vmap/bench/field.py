"""Benchmark of the neural field (``o2vmap bench field``) on 7-Scenes kitchen frames against a 2 cm TSDF peer.

Every ``--stride``-th of frames ``0 .. --frames - 1`` is mapped (FieldTrainer, default CPU preset); frames
``--heldout-first .. --heldout-first + --heldout - 1`` (default 101-110) are held out. On each held-out
frame the field
is rendered at 1/``--eval-scale`` resolution (the intrinsics scaled so each rendered pixel is the ray of
full-res pixel
``(s u, s v)``), and compared with that frame's measured depth and color:

- ``depth_l1_m``: mean |rendered - measured| over pixels with measured depth (a pixel rendered with no
surface counts
  as depth 0, so holes are not hidden);
- ``psnr_db``: color PSNR over all evaluated pixels (colors in [0, 1]); ``psnr_depth_pixels_db``: the same
  over the pixels with measured depth only (the sensor has none on ~11% of them: black, glossy counter top);
- ``tsdf_depth_l1_m``: the same depth L1 for an Open3D ScalableTSDFVolume (voxel 2 cm, truncation 8 cm)
integrated from
  the same mapped frames, its marching-cubes mesh ray cast at the same pixels;
- ``mapping_fps``: mapped frames / seconds inside ``FieldTrainer.step`` (frame decoding excluded);
  ``iters_per_s``: Adam steps / the same seconds;
- ``threads``: torch and core threads (``--threads``; by default every core the process may run on);
- ``mapping_fps_cpu``, ``iters_per_s_cpu``: the same per second of this process's CPU time summed over its
  threads (with one thread: the rates on an unshared core; wall-clock rates on a shared machine depend on the
  other load);
- ``depth_l1_both_m``, ``tsdf_depth_l1_both_m``: depth L1 of field and TSDF on the pixels where both render a
  surface (with the TSDF peer only).

Frames are read by the 7-Scenes reader, which registers the raw color images to the depth camera through
each frame's depth, with the Kinect RGB camera's 2.5 cm offset from the IR camera
(:mod:`o2vmap.datasets.registration`; the held-out targets are registered the same way).
``--no-color-baseline`` registers as if the two cameras shared their optical centre (this benchmark's
targets before 2026-12-17), ``--no-register-color`` uses the images as stored; ``color_registered`` and
``color_baseline_m`` in the JSON say which.

Prints one JSON object with ``--json`` (details go to stderr).
"""

from __future__ import annotations

import functools
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

_FX = _FY = 585.0
_CX, _CY = 320.0, 240.0


@dataclass
class FieldBenchOptions:
    """What ``o2vmap bench field`` maps and evaluates (its command-line options)."""

    data: Path = field(
        default_factory=lambda: Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    )
    """7-Scenes folder (``frame-XXXXXX.*``)."""
    frames: int = 100
    """Map among frames ``0 .. frames - 1``."""
    stride: int = 2
    """Map every ``stride``-th frame."""
    heldout_first: int = 101
    """First held-out frame."""
    heldout: int = 10
    """Number of held-out frames."""
    eval_scale: int = 4
    """Render held-out views at 1/scale resolution."""
    threads: int | None = None
    """Torch and core threads (None: every core this process may run on)."""
    tsdf: bool = True
    """Run the Open3D TSDF peer."""
    register_color: bool = True
    """Register color to depth (False: the color images as stored)."""
    color_baseline: bool = True
    """Register through the depth with the Kinect RGB camera's offset (False: shared optical centre)."""
    mesh: Path | None = None
    """Also write the field's mesh to this PLY."""

    def check(self) -> None:
        """Refuse impossible options (ValueError / FileNotFoundError naming the option)."""
        if not Path(self.data).is_dir():
            raise FileNotFoundError(f"--data: 7-Scenes folder not found at {self.data} (set O2V_DATA)")
        if self.stride < 1 or self.frames < 1 or self.eval_scale < 1:
            raise ValueError("--stride, --frames, --eval-scale: expected positive integers")
        if self.heldout < 1 or self.heldout_first < 0:
            raise ValueError("--heldout: expected >= 1, --heldout-first: expected >= 0")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"--threads: expected a positive integer, got {self.threads}")


@functools.lru_cache(maxsize=2)
def _open(root: Path, register_color: bool, color_baseline: bool = True) -> Any:
    """The 7-Scenes dataset at ``root`` (opened once per process)."""
    from o2vmap.datasets import load

    return load(
        root,
        format="sevenscenes",
        color_intrinsics="auto" if register_color else "none",
        color_translation="auto" if register_color and color_baseline else None,
    )


def load_frames(
    root: Path, indices: list[int], register_color: bool = True, color_baseline: bool = True
) -> list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.float64]]]:
    """Read 7-Scenes frames through the dataset reader: rgb (H, W, 3) uint8, depth (H, W) m (0 = none), pose.

    Args:
        root: The 7-Scenes folder.
        indices: Frame numbers (``frame-XXXXXX``) to read.
        register_color: Register color to depth (the reader's default for raw 7-Scenes frames); False reads
            the color images as stored.
        color_baseline: Register through the depth with the Kinect RGB camera's offset (the reader's
            default); False: as if the cameras shared their optical centre.

    Raises:
        FileNotFoundError: A requested frame is not in the folder.
    """
    ds = _open(Path(root), register_color, color_baseline)
    position = {int(n): i for i, n in enumerate(ds.indices)}
    missing = [i for i in indices if i not in position]
    if missing:
        raise FileNotFoundError(f"--data: frames {missing[:5]} not found in {root}")
    frames = []
    for i in indices:
        f = ds[position[i]]
        frames.append((f.rgb, f.depth, f.pose))
    return frames


def _intrinsics(scale: int = 1) -> npt.NDArray[np.float64]:
    """K of the 640x480 images, or of the 1/scale grid of pixels (s u, s v)."""
    return np.array([[_FX / scale, 0, _CX / scale], [0, _FY / scale, _CY / scale], [0, 0, 1]])


def _depth_l1(pred: npt.NDArray[np.float32], gt: npt.NDArray[np.float32]) -> tuple[float, float]:
    """Mean |pred - gt| over gt > 0 (non-finite pred counts as 0), and the share of those with pred > 0."""
    ok = gt > 0
    p = np.where(np.isfinite(pred), pred, 0.0)[ok]
    return float(np.abs(p - gt[ok]).mean()), float((p > 0).mean())


def _tsdf_depths(
    frames: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.float64]]],
    eval_poses: list[npt.NDArray[np.float64]],
    scale: int,
) -> tuple[list[npt.NDArray[np.float32]], list[npt.NDArray[np.float32]], float]:
    """Integrate a 2 cm TSDF with Open3D and ray cast its mesh at the eval poses: z-depths, colors, seconds."""
    import open3d as o3d

    t0 = time.perf_counter()
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=0.02, sdf_trunc=0.08, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8
    )
    intr = o3d.camera.PinholeCameraIntrinsic(640, 480, _FX, _FY, _CX, _CY)
    for rgb, depth, pose in frames:
        img = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)),
            o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0,
            depth_trunc=6.0,
            convert_rgb_to_intensity=False,
        )
        vol.integrate(img, intr, np.linalg.inv(pose))
    mesh = vol.extract_triangle_mesh()
    seconds = time.perf_counter() - t0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    from o2vmap.geometry import pixel_rays

    h, w = 480 // scale, 640 // scale
    vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out, colors = [], []
    tri = np.asarray(mesh.triangles)
    vcol = np.asarray(mesh.vertex_colors)
    for pose in eval_poses:
        o, d = pixel_rays(pose, _intrinsics(scale), uu.reshape(-1), vv.reshape(-1))
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.concatenate([o, d / norm], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        hit = ans["t_hit"].numpy()
        z = np.where(np.isfinite(hit), hit / norm[:, 0], 0.0).astype(np.float32)
        out.append(z.reshape(h, w))
        ok = np.isfinite(hit)
        prim = ans["primitive_ids"].numpy()[ok].astype(np.int64)
        uv = ans["primitive_uvs"].numpy()[ok]
        col = np.zeros((hit.shape[0], 3), np.float32)
        if tri.size and vcol.size:
            f = tri[prim]
            col[ok] = (
                vcol[f[:, 0]] * (1 - uv[:, :1] - uv[:, 1:2]) + vcol[f[:, 1]] * uv[:, :1] + vcol[f[:, 2]] * uv[:, 1:2]
            )
        colors.append(col.reshape(h, w, 3))
    return out, colors, seconds


def run_field_bench(options: FieldBenchOptions, cfg: Any) -> dict[str, Any]:
    """Map the 7-Scenes frames with the field, render the held-out views, compare with the TSDF peer.

    Args:
        options: What to map and evaluate.
        cfg: The field's settings (:class:`~o2vmap.field.config.FieldConfig`).

    Returns:
        The result row (see the module docstring); details go to stderr.
    """
    import torch

    from o2vmap import _core
    from o2vmap.field import FieldTrainer

    options.check()
    root = Path(options.data)
    if options.threads is not None:
        threads = options.threads
    elif hasattr(os, "sched_getaffinity"):  # the cores this process may run on (Linux)
        threads = len(os.sched_getaffinity(0))
    else:
        threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    _core.set_num_threads(threads)
    vmap = _core.VoxelMap(voxel_size=0.16)
    trainer = FieldTrainer(vmap, cfg)
    K = _intrinsics()
    mapped = []
    step_seconds = 0.0
    step_cpu = 0.0
    iters = 0
    t_all = time.perf_counter()
    register = options.register_color
    baseline = options.color_baseline
    for i in range(0, options.frames, options.stride):
        ((rgb, depth, pose),) = load_frames(root, [i], register, baseline)
        c0 = time.process_time()
        stats = trainer.step(rgb=rgb, depth=depth, pose=pose, K=K)
        step_cpu += time.process_time() - c0
        step_seconds += stats.seconds
        iters += stats.iterations
        mapped.append((rgb, depth, pose))
        print(
            f"frame {i:4d}: loss {stats.loss:.4f} depth {stats.depth_loss:.4f} color {stats.color_loss:.4f} "
            f"+{stats.new_voxels} voxels {stats.seconds * 1000:.0f} ms",
            file=sys.stderr,
        )
    wall = time.perf_counter() - t_all
    s = options.eval_scale
    held = load_frames(
        root, list(range(options.heldout_first, options.heldout_first + options.heldout)), register, baseline
    )
    l1s, covs, psnrs, psnrs_measured, field_depths = [], [], [], [], []
    t0 = time.perf_counter()
    for rgb, depth, pose in held:
        view = trainer.render(pose, _intrinsics(s), 640 // s, 480 // s)
        field_depths.append(view.depth)
        l1, cov = _depth_l1(view.depth, depth[::s, ::s])
        l1s.append(l1)
        covs.append(cov)
        err = ((view.color - rgb[::s, ::s].astype(np.float32) / 255.0) ** 2).mean(axis=-1)
        psnrs.append(-10.0 * np.log10(max(float(err.mean()), 1e-12)))
        measured = depth[::s, ::s] > 0
        if measured.any():
            psnrs_measured.append(-10.0 * np.log10(max(float(err[measured].mean()), 1e-12)))
    render_s = time.perf_counter() - t0
    result = {
        "mapping_fps": len(mapped) / step_seconds,
        "iters_per_s": iters / step_seconds,
        "depth_l1_m": float(np.mean(l1s)),
        "psnr_db": float(np.mean(psnrs)),
        "psnr_depth_pixels_db": float(np.mean(psnrs_measured)) if psnrs_measured else None,
        "tsdf_depth_l1_m": None,
        "frames": len(mapped),
        "color_registered": register,
        "color_baseline_m": _open(root, register, baseline).color_translation,
        "threads": threads,
        "mapping_fps_cpu": len(mapped) / step_cpu,
        "iters_per_s_cpu": iters / step_cpu,
    }
    print(
        f"field: {vmap.num_base_voxels} voxels, {vmap.num_corners} corners, stream wall {wall:.1f} s, "
        f"render {render_s / len(held):.2f} s/view at {640 // s}x{480 // s}, coverage {np.mean(covs):.3f}; "
        f"step CPU time {step_cpu:.1f} s for {step_seconds:.1f} s wall on {threads} thread(s) "
        f"({len(mapped) / step_cpu:.2f} mapped frames, {iters / step_cpu:.1f} iters per CPU second)",
        file=sys.stderr,
    )
    if options.tsdf:
        depths, tsdf_colors, tsdf_s = _tsdf_depths(mapped, [p for _, _, p in held], s)
        tsdf_psnr = np.mean(
            [
                -10 * np.log10(max(float(((c - h[0][::s, ::s] / 255.0) ** 2).mean()), 1e-12))
                for c, h in zip(tsdf_colors, held, strict=True)
            ]
        )
        t_l1, t_cov = zip(*(_depth_l1(d, h[1][::s, ::s]) for d, h in zip(depths, held, strict=True)), strict=True)
        result["tsdf_depth_l1_m"] = float(np.mean(t_l1))
        both_f, both_t = [], []
        for fd, td, h in zip(field_depths, depths, held, strict=True):
            gt = h[1][::s, ::s]
            ok = (gt > 0) & (fd > 0) & (td > 0)
            both_f.append(np.abs(fd[ok] - gt[ok]).mean())
            both_t.append(np.abs(td[ok] - gt[ok]).mean())
        result["depth_l1_both_m"] = float(np.mean(both_f))
        result["tsdf_depth_l1_both_m"] = float(np.mean(both_t))
        print(
            f"tsdf: integrate+mesh {tsdf_s:.1f} s, coverage {np.mean(t_cov):.3f}; depth L1 where both have a "
            f"surface: field {np.mean(both_f):.4f} m, tsdf {np.mean(both_t):.4f} m; tsdf mesh color PSNR "
            f"{tsdf_psnr:.2f} dB (holes black)",
            file=sys.stderr,
        )
    if options.mesh is not None:
        from o2vmap.field.mesh import extract_mesh
        from o2vmap.io.mesh_ply import write_mesh_ply

        write_mesh_ply(options.mesh, extract_mesh(trainer.field))
    return result
