"""The simulator: camera convention, exact depth, multi-view consistency, GT instances vs pybullet AABBs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

import o2vmap.datasets.sim as sim_module  # noqa: E402
from o2vmap.datasets import Dataset, Frame, Intrinsics, load  # noqa: E402
from o2vmap.datasets.sim import Simulator, linearize_depth, look_at, make_scene  # noqa: E402
from o2vmap.datasets.sim_scenes import SCENES  # noqa: E402


def backproject(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of all pixels with depth, and their (row, column)."""
    k = frame.intrinsics
    v, u = np.nonzero(frame.depth > 0)
    z = frame.depth[v, u].astype(np.float64)
    cam = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)
    return cam @ frame.pose[:3, :3].T + frame.pose[:3, 3], v, u


def reprojection_errors(a: Frame, b: Frame) -> np.ndarray:
    """|z_b(p) - D_b(pi_b(p))| for pixels of ``a`` back-projected and seen by ``b`` (bilinear D_b, 4 valid
    taps)."""
    points, _, _ = backproject(a)
    world_to_b = np.linalg.inv(b.pose)
    cam = points @ world_to_b[:3, :3].T + world_to_b[:3, 3]
    k = b.intrinsics
    z = cam[:, 2]
    front = z > 1e-3
    cam, z = cam[front], z[front]
    x = k.fx * cam[:, 0] / z + k.cx
    y = k.fy * cam[:, 1] / z + k.cy
    inside = (x >= 0) & (y >= 0) & (x < k.width - 1) & (y < k.height - 1)
    x, y, z = x[inside], y[inside], z[inside]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    d = b.depth.astype(np.float64)
    taps = np.stack([d[y0, x0], d[y0, x0 + 1], d[y0 + 1, x0], d[y0 + 1, x0 + 1]])
    valid = np.all(taps > 0, axis=0)
    looked = taps[0] * (1 - fx) * (1 - fy) + taps[1] * fx * (1 - fy) + taps[2] * (1 - fx) * fy + taps[3] * fx * fy
    return np.abs(looked - z)[valid]


OCCLUSION_GATE = 0.05
"""A point of frame a whose depth in b is off b's depth by more than this (m) is hidden in b (a surface in
front) or lies across a depth edge: not "seen in both". Half a pixel of camera error shows up far below it."""


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_scene(tmp_path_factory.mktemp("sim") / "tabletop", "tabletop", frames=10, seed=3)


def test_pixel_rays_and_depth_are_exact() -> None:
    """A rolled, tilted camera over the floor: rendered depth equals the analytic ray/plane depth per
    pixel."""
    with Simulator("cluttered", seed=0, width=96, height=72) as sim:
        pose = look_at(np.array([-2.0, 1.9, 0.7]), np.array([-2.3, 0.3, 0.0]))
        roll = np.deg2rad(30.0)
        rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        pose[:3, :3] = pose[:3, :3] @ rz
        frame = sim.render(pose)
        floor_ids = [o.instance_id for o in sim.room if o.cls == "floor"]
    assert len(floor_ids) == 1, "the room's floor is labelled"
    k = frame.intrinsics
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=-1) @ pose[:3, :3].T
    analytic = -pose[2, 3] / rays[..., 2]  # depth where the ray meets z = 0 (the ray has unit camera z)
    floor = (frame.instances == floor_ids[0]) & (analytic > 0) & (rays[..., 2] < 0)
    # keep floor pixels away from walls: where the analytic floor point lies inside the room
    hit = pose[:3, 3] + rays * analytic[..., None]
    sx, sy = (s / 2 - 0.05 for s in sim.spec.room[:2])
    floor &= (np.abs(hit[..., 0]) < sx) & (np.abs(hit[..., 1]) < sy)
    assert floor.sum() > 0.3 * floor.size
    err = np.abs(frame.depth - analytic)[floor]
    assert np.median(err) < 1e-4, f"median {np.median(err)}"  # a half-pixel offset would give ~1 cm here
    assert np.percentile(err, 99) < 1e-3


def test_linearize_depth_endpoints() -> None:
    np.testing.assert_allclose(linearize_depth(np.array([0.0, 1.0]), 0.1, 10.0), [0.1, 10.0])


def reprojection_medians(ds: Dataset) -> list[float]:
    """Median reprojection error (m) over pixels seen in both, per consecutive pair; asserts they overlap."""
    medians = []
    for i in range(len(ds) - 1):
        a, b = ds[i], ds[i + 1]
        err = reprojection_errors(a, b)
        seen = err[err < OCCLUSION_GATE]
        assert seen.size > 0.2 * a.depth.size, f"frames {i}, {i + 1} barely overlap"
        medians.append(float(np.median(seen)))
    return medians


def aabb_excess(ds: Dataset) -> dict[int, float]:
    """Per instance: how far (m) its farthest GT point lies outside its AABB, beyond its visual margin."""
    gt = ds.ground_truth
    assert gt is not None
    worst: dict[int, float] = {}
    for frame in ds:
        points, v, u = backproject(frame)
        ids = frame.instances[v, u]
        assert set(np.unique(frame.instances)) <= {0, *gt.objects}
        for instance_id, obj in gt.objects.items():
            mine = points[ids == instance_id]
            if len(mine) == 0:
                continue
            lo, hi = np.asarray(obj["aabb_min"]), np.asarray(obj["aabb_max"])
            outside = np.linalg.norm(np.maximum(lo - mine, 0) + np.maximum(mine - hi, 0), axis=1)
            excess = float(outside.max()) - float(obj["visual_margin"])
            worst[instance_id] = max(worst.get(instance_id, -1.0), excess)
    return worst


def test_reprojection_between_nearby_frames(tabletop: Path) -> None:
    medians = reprojection_medians(load(tabletop))
    print(f"tabletop 160x120 reprojection median errors (m): {np.round(medians, 5).tolist()}")
    assert max(medians) < 0.002


def test_reprojection_check_catches_half_a_pixel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the textbook OpenGL pixel centres (half a pixel off for TinyRenderer) the check above fails."""
    right = sim_module.projection_matrix

    def textbook(k: Intrinsics, near: float = sim_module.NEAR, far: float = sim_module.FAR) -> np.ndarray:
        proj = right(k, near, far).copy()
        proj[0, 2] = 1.0 - 2.0 * (k.cx + 0.5) / k.width
        proj[1, 2] = 2.0 * (k.cy + 0.5) / k.height - 1.0
        return proj

    monkeypatch.setattr(sim_module, "projection_matrix", textbook)
    root = make_scene(tmp_path / "off", "tabletop", frames=8, seed=3, width=96, height=72)
    assert max(reprojection_medians(load(root))) > 0.002


def test_gt_instances_lie_inside_pybullet_aabbs(tabletop: Path) -> None:
    ds = load(tabletop)
    worst = aabb_excess(ds)
    objects = {i for i, o in ds.ground_truth.objects.items() if o["asset"] != "room"}
    assert objects <= set(worst), "every object is seen at least once"
    assert {ds.ground_truth.class_of(i) for i in set(worst) - objects} >= {"floor", "wall"}, "the room is labelled"
    for instance_id, excess in worst.items():
        assert excess < 0.01, f"{ds.ground_truth.class_of(instance_id)}: {excess:.4f} m outside its AABB"


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_scene_builds_with_gt(name: str, tmp_path: Path) -> None:
    root = make_scene(tmp_path / name, name, frames=8, seed=1, width=96, height=72)
    ds = load(root)
    assert ds.format == "o2v" and len(ds) == 8
    labelled = json.loads((root / "gt" / "objects.json").read_text())
    queries = json.loads((root / "gt" / "queries.json").read_text())
    assert len(queries) >= 3
    objects = {i: o for i, o in labelled.items() if o["asset"] != "room"}
    room = sorted(o["class"] for o in labelled.values() if o["asset"] == "room")
    assert room == ["ceiling", "floor", "wall", "wall", "wall", "wall"]  # the room's surfaces, after the objects
    assert sorted(int(i) for i in labelled) == list(range(1, len(labelled) + 1))
    assert max(int(i) for i in objects) == len(objects)
    classes = {o["class"] for o in objects.values()}
    assert all(set(q["classes"]) <= classes and q["classes"] for q in queries)  # the queries name objects only
    visible = set().union(*(np.unique(f.instances).tolist() for f in ds)) - {0}
    assert len(visible & {int(i) for i in objects}) >= len(objects) - 1  # at 8 frames one small object may hide
    assert (np.concatenate([f.instances.reshape(-1) for f in ds]) == 0).mean() < 0.01  # nearly every pixel labelled
    for frame in ds:
        assert frame.depth.dtype == np.float32 and (frame.depth > 0).mean() > 0.99  # a closed room
    assert max(reprojection_medians(ds)) < 0.002
    for instance_id, excess in aabb_excess(ds).items():
        assert excess < 0.01, f"{ds.ground_truth.class_of(instance_id)}: {excess:.4f} m outside its AABB"
    # objects stand apart: footprints on one level do not overlap
    boxes = [(np.array(o["aabb_min"]), np.array(o["aabb_max"])) for o in objects.values()]
    for i, (lo1, hi1) in enumerate(boxes):
        for lo2, hi2 in boxes[i + 1 :]:
            same_level = abs(lo1[2] - lo2[2]) < 0.02
            overlap = np.all(np.minimum(hi1[:2], hi2[:2]) > np.maximum(lo1[:2], lo2[:2]))
            assert not (same_level and overlap)


def test_deterministic_for_a_seed() -> None:
    with (
        Simulator("living", seed=5, width=48, height=36) as a,
        Simulator("living", seed=5, width=48, height=36) as b,
    ):
        fa, fb = next(a.frames(2)), next(b.frames(2))
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.instances, fb.instances)
        assert a.objects == b.objects
    with Simulator("living", seed=6, width=48, height=36) as c:
        assert not np.allclose(c.poses(2), a.poses(2))


def test_poses_are_opencv_and_rigid() -> None:
    with Simulator("tabletop", seed=0, width=32, height=24) as sim:
        poses = sim.poses(20)
        target = np.asarray(sim.spec.trajectory.target)
    for pose in poses:
        r = pose[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)
        assert r[2, 1] < 0  # camera y (down in the image) points down in the world (z up)
        to_target = target - pose[:3, 3]
        assert to_target @ r[:, 2] > 0.8 * np.linalg.norm(to_target)  # z looks roughly at the scene centre
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.5 * steps.min() + 0.05  # smooth: no jumps


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", sorted(SCENES))
def test_camera_path_keeps_clear_of_objects(name: str, seed: int) -> None:
    with Simulator(name, seed=seed, width=16, height=12) as sim:
        sim.poses(360)  # raises when the camera passes through an object or a wall


def test_unknown_scene() -> None:
    with pytest.raises(KeyError, match="known scenes: tabletop"):
        Simulator("kitchen")
