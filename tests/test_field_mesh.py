from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import FieldConfig, Mesh, NeuralField, extract_mesh
from o2vmap.field.losses import occupancy_bce
from o2vmap.io.mesh_ply import read_mesh_ply, write_mesh_ply

RADIUS = 0.3


@pytest.fixture(scope="module")
def sphere_field() -> NeuralField:
    torch.set_num_threads(1)
    _core.set_num_threads(1)
    vm = _core.VoxelMap(voxel_size=0.16)
    g = np.arange(-0.56, 0.57, 0.08, dtype=np.float32)
    vm.allocate_points(np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3))
    cfg = FieldConfig(seed=0)
    cfg.mesh.subdivisions = 4
    field = NeuralField(vm, cfg)
    field.sync_tables()
    opt = torch.optim.Adam(field.parameters(), lr=0.01)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        pts = (torch.rand(4096, 3, generator=gen) - 0.5) * 1.1
        occ, col = field(pts)
        target = (pts.norm(dim=1) < RADIUS).float()
        loss = occupancy_bce(occ, target) + ((col - torch.tensor([0.8, 0.2, 0.1])) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return field


def test_sphere_mesh_is_closed_and_near_radius(sphere_field, tmp_path):
    mesh = extract_mesh(sphere_field)
    assert mesh.faces.shape[0] > 100
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    counts = Counter(map(tuple, edges))
    assert set(counts.values()) == {2}, "every edge must be shared by exactly two faces"
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(np.median(r) - RADIUS) < 0.02
    assert np.abs(r - RADIUS).max() < 0.06
    assert np.abs(mesh.colors.astype(float).mean(0) - [204, 51, 25]).max() < 25
    path = write_mesh_ply(tmp_path / "sphere.ply", mesh)
    back = read_mesh_ply(path)
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.colors, mesh.colors)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_ply_is_binary_little_endian(tmp_path):
    mesh = Mesh(
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
        np.array([[0, 1, 2]], np.int32),
        np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8),
    )
    data = (write_mesh_ply(tmp_path / "t.ply", mesh)).read_bytes()
    head, body = data.split(b"end_header\n")
    assert b"format binary_little_endian 1.0" in head
    assert b"property uchar red" in head and b"property list uchar int vertex_indices" in head
    assert len(body) == 3 * 15 + 13
    with pytest.raises(ValueError, match="mesh.faces"):
        write_mesh_ply(tmp_path / "bad.ply", Mesh(mesh.vertices, np.array([[0, 1, 5]], np.int32), mesh.colors))


def test_empty_map_gives_empty_mesh():
    field = NeuralField(_core.VoxelMap(voxel_size=0.16), FieldConfig())
    mesh = extract_mesh(field)
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
