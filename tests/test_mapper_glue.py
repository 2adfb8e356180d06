"""Mapper glue: back-projection of masks, label maps into the core, relevance compositing, segment rules, config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapper_fakes import FixedSegmenter, TableEmbedder, text_vector
from o2vmap import _core
from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame, Intrinsics
from o2vmap.mapper import Mapper
from o2vmap.perception.masks import MaskSet
from o2vmap.semantic.integrate import SemanticObservation, backproject_masks, integrate_observation
from o2vmap.semantic.perceive import upscale_masks
from o2vmap.semantic.render import (
    RelevanceSamples,
    adaptive_threshold,
    composite_relevance,
    samples_from_depth,
    segment_mask,
)

torch.set_num_threads(1)

W, H = 32, 24
K = Intrinsics(W, H, 30.0, 30.0, (W - 1) / 2, (H - 1) / 2)


def _pose(tx: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = tx
    return pose


def _wall_frame(index: int = 0, depth: float = 1.0) -> Frame:
    """A camera at the origin looking down +z at a wall; left half instance 1, right half instance 2."""
    inst = np.ones((H, W), np.int32)
    inst[:, W // 2 :] = 2
    rgb = np.zeros((H, W, 3), np.uint8)
    return Frame(rgb, np.full((H, W), depth, np.float32), _pose(), K, index, float(index), inst)


def _two_masks() -> np.ndarray:
    masks = np.zeros((2, H, W), bool)
    masks[0, :, : W // 2] = True
    masks[1, :, W // 2 :] = True
    return masks


def _semantic_config(**changes: object) -> MapperConfig:
    config = MapperConfig(semantic_every=1, **changes)  # type: ignore[arg-type]
    config.field.enabled = False
    config.perception.min_mask_area = 0.0
    config.perception.instance_point_stride = 1
    config.core.instance_min_points = 5
    return config


def test_backproject_masks_matches_a_plain_loop() -> None:
    rng = np.random.default_rng(0)
    masks = rng.random((3, H, W)) < 0.3
    depth = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0.0
    depth[0, 0] = np.nan
    pose = np.eye(4)
    pose[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.sign(np.linalg.det(np.eye(3)))
    if np.linalg.det(pose[:3, :3]) < 0:
        pose[:3, 0] *= -1
    pose[:3, 3] = [0.3, -0.2, 1.0]
    Km = K.matrix()
    offsets, points = backproject_masks(masks, depth, Km, pose, stride=2)
    for m in range(3):
        expected = []
        for v in range(0, H, 2):
            for u in range(0, W, 2):
                z = depth[v, u]
                if masks[m, v, u] and np.isfinite(z) and 0.05 <= z <= 12.0:
                    cam = np.array([(u - Km[0, 2]) * z / Km[0, 0], (v - Km[1, 2]) * z / Km[1, 1], z])
                    expected.append(pose[:3, :3] @ cam + pose[:3, 3])
        got = points[offsets[m] : offsets[m + 1]]
        np.testing.assert_allclose(got, np.array(expected).reshape(-1, 3), atol=1e-5)
    assert offsets[-1] == points.shape[0]


def test_backproject_masks_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="masks"):
        backproject_masks(np.zeros((1, 4, 4), bool), np.zeros((5, 4), np.float32), K.matrix(), np.eye(4))
    with pytest.raises(ValueError, match="stride"):
        backproject_masks(np.zeros((1, 4, 4), bool), np.zeros((4, 4), np.float32), K.matrix(), np.eye(4), 0)
    with pytest.raises(ValueError, match="K"):
        backproject_masks(np.zeros((1, 4, 4), bool), np.zeros((4, 4), np.float32), np.eye(4), np.eye(4))


def test_label_maps_reach_the_core_queues_and_instances() -> None:
    dim = 16
    vmap = _core.VoxelMap(feature_dim=dim, instance_min_points=5)
    fa, fb = text_vector("left", dim), text_vector("right", dim)
    obs = SemanticObservation(MaskSet.from_masks(_two_masks()), np.stack([fa, fb]), np.ones(2, np.float32))
    frame = _wall_frame()
    stats, ids = integrate_observation(vmap, frame.depth, K.matrix(), frame.pose, obs, frame_index=0, point_stride=1)
    assert stats["votes"] > 0 and stats["masks"] == 2
    assert stats["instances_new"] == 2 and ids.tolist() == [0, 1]
    # leaves left of the image center (x < -0.05 m at z = 1) hold feature a at scale 0, right ones feature b
    leaf_ids, feats, observed = vmap.fused_features(scale=0)
    centers = vmap.nodes()[0][leaf_ids]
    left = observed & (centers[:, 0] < -0.1)
    right = observed & (centers[:, 0] > 0.1)
    assert left.any() and right.any()
    np.testing.assert_allclose(feats[left] @ fa, 1.0, atol=2e-3)
    np.testing.assert_allclose(feats[right] @ fb, 1.0, atol=2e-3)
    table = vmap.instances()
    assert table["centroids"][0][0] < 0 < table["centroids"][1][0]


def test_observation_checks_rows() -> None:
    with pytest.raises(ValueError, match="features"):
        SemanticObservation(MaskSet.from_masks(_two_masks()), np.zeros((3, 4)), np.ones(2))
    with pytest.raises(ValueError, match="confidence"):
        SemanticObservation(MaskSet.from_masks(_two_masks()), np.zeros((2, 4)), np.ones(3))


def _plain_composite(vmap: _core.VoxelMap, samples: RelevanceSamples, table: dict[int, float]) -> np.ndarray:
    """Reference: per pixel, loop over samples; weighted mean of the relevancy of observed leaves."""
    h, w, n = samples.weights.shape
    out = np.zeros((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            num = den = 0.0
            for i in range(n):
                wt = float(samples.weights[y, x, i])
                if wt <= 0:
                    continue
                leaf = int(vmap.leaf_of_points(samples.points[y, x, i][None].astype(np.float32))[0])
                if leaf in table:
                    num += wt * table[leaf]
                    den += wt
            out[y, x] = num / den if den > 0 else 0.0
    return out


def test_composite_relevance_matches_a_plain_reference() -> None:
    rng = np.random.default_rng(1)
    vmap = _core.VoxelMap(feature_dim=4)
    vmap.allocate_points(rng.uniform(-0.5, 0.5, (400, 3)).astype(np.float32))
    vmap.split(int(vmap.leaf_ids()[0]))
    leaf_ids = vmap.leaf_ids()
    rel = rng.uniform(0, 1, leaf_ids.size).astype(np.float32)
    observed = rng.random(leaf_ids.size) < 0.7
    points = rng.uniform(-0.7, 0.7, (6, 5, 4, 3)).astype(np.float32)  # some outside the map
    weights = rng.uniform(0, 1, (6, 5, 4)).astype(np.float32)
    weights[rng.random((6, 5, 4)) < 0.2] = 0.0
    samples = RelevanceSamples(points, weights)
    got = composite_relevance(vmap, samples, leaf_ids, rel, observed)
    table = {int(i): float(r) for i, r, o in zip(leaf_ids, rel, observed, strict=True) if o}
    np.testing.assert_allclose(got, _plain_composite(vmap, samples, table), atol=1e-6)
    assert got.dtype == np.float32 and got.shape == (6, 5)


def test_samples_from_depth_and_surface() -> None:
    depth = np.full((H, W), 2.0, np.float32)
    depth[0, 0] = 0.0
    s = samples_from_depth(depth, np.eye(4), K.matrix())
    assert s.points.shape == (H, W, 1, 3) and s.weights[0, 0, 0] == 0 and s.weights[1, 1, 0] == 1
    np.testing.assert_allclose(s.points[..., 0, 2][depth > 0], 2.0, atol=1e-6)
    assert np.isnan(s.surface[0, 0]).all()
    with pytest.raises(ValueError, match="weights"):
        RelevanceSamples(np.zeros((2, 2, 3, 3)), np.zeros((2, 2, 2)))


def test_threshold_and_segment_rules() -> None:
    rel = np.array([0.2, 0.4, 0.5, 0.9, 1.0], np.float32)
    assert adaptive_threshold(rel, np.ones(5, bool), floor=0.5, ratio=0.5) == pytest.approx(0.75)
    assert adaptive_threshold(rel, np.ones(5, bool), floor=0.8, ratio=0.0) == pytest.approx(0.8)
    assert adaptive_threshold(rel, np.zeros(5, bool), 0.5, 0.5) == float("inf")
    image = np.array([[0.1, 0.9], [0.8, 0.3]], np.float32)
    surface = np.array([[[0, 0, 0], [5, 5, 5]], [[0.1, 0, 0], [np.nan] * 3]], np.float32)
    box = (np.array([-1, -1, -1.0]), np.array([1, 1, 1.0]))
    assert segment_mask(image, 0.5).tolist() == [[False, True], [True, False]]
    assert segment_mask(image, 0.5, "instance", surface, box).tolist() == [[True, False], [True, False]]
    assert segment_mask(image, 0.5, "both", surface, box).tolist() == [[False, False], [True, False]]
    assert not segment_mask(image, 0.5, "instance", surface, None).any()
    with pytest.raises(ValueError, match="rule"):
        segment_mask(image, 0.5, "nope", surface, box)
    with pytest.raises(ValueError, match="surface"):
        segment_mask(image, 0.5, "instance")


def test_upscale_masks_keeps_scores() -> None:
    small = MaskSet.from_masks(np.array([[[1, 0], [0, 0]], [[0, 0], [0, 1]]], bool), np.array([0.9, 0.5]))
    big = upscale_masks(small, 4, 6)
    assert big.masks.shape == (2, 4, 6) and big.masks[0, :2, :3].all() and not big.masks[0, 2:].any()
    np.testing.assert_allclose(big.scores, [0.9, 0.5])


def test_mapper_semantic_only_run_answers_queries() -> None:
    mapper = Mapper(
        _semantic_config(),
        segmenter=FixedSegmenter(_two_masks()),
        embedder=TableEmbedder(["mug", "bear"]),
    )
    stats = mapper.add_frame(_wall_frame(0))
    assert stats["semantic"] and stats["votes"] > 0 and stats["instances"] == 2
    assert set(stats["seconds"]) >= {"segment", "embed", "integrate", "total"}
    hits = mapper.query("mug", top_k=2)
    assert hits[0].score == pytest.approx(1.0, abs=1e-3) and hits[0].centroid[0] < 0
    leaf_ids, rel, centers = mapper.voxel_relevance("bear")
    assert leaf_ids.shape == rel.shape == centers.shape[:1]
    assert rel[centers[:, 0] > 0.1].min() > rel[centers[:, 0] < -0.1].max()
    frame = _wall_frame(1)
    for depth in (frame.depth, None):  # measured depth, then the first-voxel fallback (no field)
        image = mapper.render_relevance("mug", frame.pose, frame.intrinsics, depth=depth)
        assert image.shape == (H, W) and image.dtype == np.float32
        assert image[:, :4].mean() > image[:, -4:].mean()
        mask = mapper.segment("mug", frame.pose, frame.intrinsics, depth=depth)
        assert mask.dtype == bool and mask[:, :6].all() and not mask[:, -6:].any()
    # a resized view through a matrix and an explicit size
    small = mapper.render_relevance("mug", frame.pose, K.resized(16, 12).matrix(), size=(16, 12))
    assert small.shape == (12, 16)
    mapper.config.query.segment_rule = "instance"
    box_mask = mapper.segment("bear", frame.pose, frame.intrinsics, depth=frame.depth)
    assert box_mask[:, -6:].all() and not box_mask[:, :6].any()


def test_leaf_snapshot_reads_the_map_under_the_lock() -> None:
    import threading

    mapper = Mapper(_semantic_config(), segmenter=FixedSegmenter(_two_masks()), embedder=TableEmbedder(["mug", "bear"]))
    mapper.add_frame(_wall_frame(0))
    snap = mapper.leaf_snapshot(colors=True)
    leaf_ids = np.asarray(mapper.map.leaf_ids())
    centers, sizes, *_ = mapper.map.nodes()
    assert snap.leaf_ids.dtype == np.int64 and np.array_equal(snap.leaf_ids, leaf_ids) and leaf_ids.size > 0
    assert np.allclose(snap.centers, centers[leaf_ids]) and np.allclose(snap.sizes, sizes[leaf_ids])
    assert snap.colors is None  # no field
    assert list(snap.instances["ids"]) == [h["id"] for h in mapper.instances()] and len(snap.instances["ids"]) == 2
    with pytest.raises(RuntimeError, match="field"):
        mapper.field_colors(snap.centers)
    # another thread holding the lock (e.g. integrating a frame) makes the snapshot wait
    got: list[object] = []
    with mapper._lock:
        reader = threading.Thread(target=lambda: got.append(mapper.leaf_snapshot()))
        reader.start()
        reader.join(timeout=0.3)
        assert reader.is_alive() and not got
    reader.join(timeout=10)
    assert len(got) == 1


def test_leaf_snapshot_colors_come_from_the_field() -> None:
    config = MapperConfig(semantic_every=100)
    config.field.optim.first_frame_iters = 1
    config.field.optim.iters_per_frame = 1
    config.field.sampling.num_rays = 64
    mapper = Mapper(config, segmenter=FixedSegmenter(_two_masks()), embedder=TableEmbedder(["mug", "bear"]))
    mapper.add_frame(_wall_frame(0))
    snap = mapper.leaf_snapshot(colors=True)
    assert snap.colors is not None and snap.colors.shape == (snap.leaf_ids.size, 3) and snap.colors.dtype == np.uint8
    assert np.array_equal(snap.colors, mapper.field_colors(snap.centers, chunk=7))  # chunking changes nothing
    assert mapper.leaf_snapshot().colors is None  # not asked for


def test_mapper_rejects_bad_inputs() -> None:
    seg, emb = FixedSegmenter(_two_masks()), TableEmbedder(["a", "b"])
    with pytest.raises(TypeError, match="config"):
        Mapper("cpu", segmenter=seg, embedder=emb)  # type: ignore[arg-type]
    mapper = Mapper(_semantic_config(), segmenter=seg, embedder=emb)
    with pytest.raises(TypeError, match="frame"):
        mapper.add_frame({"rgb": None})  # type: ignore[arg-type]
    mapper.add_frame(_wall_frame())
    frame = _wall_frame(1)
    with pytest.raises(ValueError, match="size"):
        mapper.render_relevance("a", frame.pose, K.matrix())
    with pytest.raises(ValueError, match="size"):
        mapper.render_relevance("a", frame.pose, frame.intrinsics, size=(0, 3))
    with pytest.raises(ValueError, match="pose"):
        mapper.render_relevance("a", np.eye(3), frame.intrinsics)
    with pytest.raises(ValueError, match="intrinsics"):
        mapper.render_relevance("a", frame.pose, np.eye(4), size=(4, 4))
    with pytest.raises(ValueError, match="depth"):
        mapper.render_relevance("a", frame.pose, frame.intrinsics, depth=np.ones((3, 3)))
    with pytest.raises(ValueError, match="text"):
        mapper.query("  ")
    with pytest.raises(TypeError, match="text"):
        mapper.query(3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="top_k"):
        mapper.query("a", top_k=0)
    mapper.config.query.render_source = "field"
    with pytest.raises(ValueError, match="field"):
        mapper.render_relevance("a", frame.pose, frame.intrinsics)
    with pytest.raises(RuntimeError, match="field"):
        mapper.mesh()


def test_ground_truth_backends_need_ground_truth() -> None:
    from o2vmap.perception.gt import GroundTruthSegmenter

    mapper = Mapper(_semantic_config(), segmenter=GroundTruthSegmenter(), embedder=TableEmbedder(["a", "b"]))
    frame = _wall_frame()
    frame.instances = None
    with pytest.raises(ValueError, match="instances"):
        mapper.add_frame(frame)
    oracle_like = TableEmbedder(["a"])
    oracle_like.name = "oracle"
    with pytest.raises(ValueError, match="classes"):
        Mapper(_semantic_config(), segmenter=GroundTruthSegmenter(), embedder=oracle_like)


def test_config_presets_ablations_and_round_trip() -> None:
    cpu = MapperConfig.preset("cpu")
    assert cpu.perception.segmenter == "mobilesam" and cpu.perception.embedder == "conse"
    assert cpu.semantic_every == 10 and MapperConfig.preset("paper").semantic_every == 5
    assert MapperConfig.preset("paper").core.voxel_size == 0.16
    assert cpu.replace(ablation="no-voting").core_kwargs()["queue_capacity"] == 1
    assert cpu.replace(ablation="no-voting").core_kwargs()["merge_threshold"] == 1.0
    assert cpu.replace(ablation="no-split").core_kwargs()["max_depth"] == 0
    assert cpu.core_kwargs()["max_depth"] == 3  # 2 cm leaves at object boundaries
    assert MapperConfig.preset("paper").core_kwargs()["max_depth"] == 1  # the paper's single split
    assert MapperConfig.from_dict(cpu.to_dict()) == cpu
    with pytest.raises(ValueError, match="ablation"):
        MapperConfig(ablation="none")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="preset"):
        MapperConfig.preset("gpu")
    with pytest.raises(ValueError, match="semantic_every"):
        MapperConfig(semantic_every=0)
    with pytest.raises(TypeError, match="nope"):
        cpu.replace(nope=1)


def test_no_voting_keeps_the_last_observation() -> None:
    dim = 16
    config = _semantic_config(ablation="no-voting")
    labels = ["mug"]
    masks = np.ones((1, H, W), bool)
    emb = TableEmbedder(labels, dim)
    mapper = Mapper(config, segmenter=FixedSegmenter(masks), embedder=emb)
    mapper.add_frame(_wall_frame(0))
    emb.labels[0] = "bear"
    mapper.add_frame(_wall_frame(1))
    _, feats, observed = mapper.map.fused_features(scale=0)
    np.testing.assert_allclose(feats[observed] @ text_vector("bear", dim), 1.0, atol=2e-3)


def test_background_perception_gives_the_same_map() -> None:
    maps = []
    for background in (False, True):
        config = _semantic_config()
        config.perception.background = background
        mapper = Mapper(config, segmenter=FixedSegmenter(_two_masks()), embedder=TableEmbedder(["mug", "bear"]))
        integrated = []
        for i in range(4):
            integrated += mapper.add_frame(_wall_frame(i))["integrated"]
        integrated += mapper.flush()["integrated"]
        mapper.close()
        assert integrated == [0, 1, 2, 3] and mapper.semantic_frames == 4
        leaf_ids, feats, observed = mapper.map.fused_features()
        centers = mapper.map.nodes()[0][leaf_ids]
        order = np.lexsort(centers.T)  # voxel ids may be allocated in another order: compare by position
        maps.append((centers[order], feats[order], observed[order]))
    for a, b in zip(*maps, strict=True):
        np.testing.assert_array_equal(a, b)


def test_each_backend_keeps_its_own_settings() -> None:
    # the cpu preset's MobileSAM settings stay with MobileSAM when only the segmenter name is changed
    config = MapperConfig.preset("cpu")
    config.perception.segmenter = "felzenszwalb"
    config.perception.segmenters.felzenszwalb.scale = 300.0
    assert config.perception.segmenter_config().scale == 300.0
    assert config.perception.segmenters.mobilesam.points_per_side == 8
    config.perception.segmenter = "gt"
    assert config.perception.segmenter_config() is None and config.perception.segmenter_kwargs() == {}
    # a config changed in place is checked again when the mapper is built, naming the key
    config.perception.embedder = "nope"  # type: ignore[assignment]
    with pytest.raises(ValueError, match=r"perception\.embedder: expected one of 'auto', 'clip', 'conse'"):
        Mapper(config)
    config = MapperConfig.preset("cpu")
    config.perception.segmenters.mobilesam.points_per_side = 0
    with pytest.raises(ValueError, match=r"perception\.segmenters\.mobilesam\.points_per_side: expected"):
        Mapper(config)
