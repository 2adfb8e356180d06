"""End to end on a tiny simulated scene: gt segmenter + oracle embedder (SIMULATED features from ground truth).

Checks that the queried object's instance centroid lies within 10 cm of its true position (mean of its
ground-truth pixels back-projected through the exact depth, over all frames) and that the 2D IoU of the
segmented query beats a control run whose mask features are shuffled across masks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from mapper_fakes import ShuffledEmbedder  # noqa: E402
from o2vmap.config import MapperConfig  # noqa: E402
from o2vmap.datasets.sim import Simulator  # noqa: E402
from o2vmap.mapper import Mapper  # noqa: E402
from o2vmap.perception import make_embedder, make_segmenter  # noqa: E402
from o2vmap.semantic.integrate import backproject_masks  # noqa: E402

torch.set_num_threads(1)
FRAMES, WIDTH, HEIGHT = 12, 96, 72


@pytest.fixture(scope="module")
def scene() -> dict:
    with Simulator("tabletop", seed=0, width=WIDTH, height=HEIGHT) as sim:
        frames = list(sim.frames(FRAMES))
        objects = sim.objects_json()
        queries = sim.queries_json()
    return {"frames": frames, "objects": objects, "queries": queries}


@pytest.fixture(scope="module")
def oracle():  # noqa: ANN201
    return make_embedder("oracle")


def _config() -> MapperConfig:
    config = MapperConfig(semantic_every=2)
    config.field.enabled = False  # semantic-only: queries render from the measured depth of each view
    config.perception.min_mask_area = 0.0
    config.perception.instance_point_stride = 1
    config.core.instance_min_points = 10
    return config


def _run(scene: dict, embedder: object) -> Mapper:
    classes = {int(i): str(o["class"]) for i, o in scene["objects"].items()}
    mapper = Mapper(_config(), segmenter=make_segmenter("gt"), embedder=embedder, classes=classes)
    for frame in scene["frames"]:
        mapper.add_frame(frame)
    return mapper


def _ids_of(scene: dict, classes: list[str]) -> list[int]:
    return [int(i) for i, o in scene["objects"].items() if o["class"] in classes]


def _mean_iou(mapper: Mapper, scene: dict, query: dict) -> float:
    ids = _ids_of(scene, query["classes"])
    ious = []
    for frame in scene["frames"]:
        gt = np.isin(frame.instances, ids)
        if not gt.any():
            continue
        pred = mapper.segment(query["text"], frame.pose, frame.intrinsics, depth=frame.depth)
        ious.append((pred & gt).sum() / (pred | gt).sum())
    return float(np.mean(ious))


def _true_position(scene: dict, instance_id: int) -> np.ndarray:
    points = []
    for f in scene["frames"]:
        _, pts = backproject_masks((f.instances == instance_id)[None], f.depth, f.intrinsics.matrix(), f.pose)
        points.append(pts)
    return np.concatenate(points).mean(axis=0)


def test_queried_instance_is_found_and_beats_shuffled_features(scene: dict, oracle: object) -> None:
    mapper = _run(scene, oracle)
    summary = mapper.summary()
    assert summary["simulated_features"] and summary["frames"] == FRAMES and summary["semantic_frames"] == 6
    query = next(q for q in scene["queries"] if q["text"] == "teddy bear")
    (bear,) = _ids_of(scene, query["classes"])
    hits = mapper.query(query["text"], top_k=3)
    assert hits, "no instance answered the query"
    error = np.linalg.norm(hits[0].centroid - _true_position(scene, bear))
    assert error < 0.10, f"teddy bear instance centroid {error:.3f} m from the truth"
    assert hits[0].relevancy > 0.5

    control = _run(scene, ShuffledEmbedder(oracle))
    iou = _mean_iou(mapper, scene, query)
    iou_control = _mean_iou(control, scene, query)
    assert iou > 0.5, f"IoU {iou:.3f}"
    assert iou > iou_control + 0.2, f"IoU {iou:.3f} vs shuffled-feature control {iou_control:.3f}"
    # over all the scene's queries the map also beats the control on average
    visible = [
        q
        for q in scene["queries"]
        if any(np.isin(f.instances, _ids_of(scene, q["classes"])).any() for f in scene["frames"])
    ]
    full = np.mean([_mean_iou(mapper, scene, q) for q in visible])
    shuffled = np.mean([_mean_iou(control, scene, q) for q in visible])
    assert full > shuffled, f"mean IoU {full:.3f} vs control {shuffled:.3f}"
