"""Settings of the :class:`~o2vmap.mapper.Mapper`: core map, field, perception, queries; presets and ablations.

Every setting is a dataclass field with a docstring. :meth:`MapperConfig.preset` gives the two named presets:

- ``cpu``: runs a 2-core machine without a GPU at >= 1 mapped frame per second including perception (MobileSAM
  with an 8x8 point grid on a downscaled image, ConSE features, a light field schedule, semantics every 10th
  frame);
- ``paper``: the O2V-Mapping seed's settings (16 cm voxels split once to 8 cm, 3 scales, SAM + CLIP, semantics
  every 5th frame) for a GPU.

``ablation`` maps the paper's ablations onto core settings (see :meth:`MapperConfig.core_kwargs`).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from dataclasses import field as _field
from typing import Any, Literal

from o2vmap.field.config import FieldConfig
from o2vmap.perception.relevancy import DEFAULT_NEGATIVES

ABLATIONS: tuple[str, ...] = ("full", "no-voting", "no-split")
"""Names accepted by :attr:`MapperConfig.ablation`."""

PRESETS: tuple[str, ...] = ("cpu", "paper")
"""Names accepted by :meth:`MapperConfig.preset`."""


@dataclass
class CoreConfig:
    """Settings of the Rust ``VoxelMap`` (keyword arguments of its constructor)."""

    voxel_size: float = 0.16
    """Edge of a base voxel in meters (the paper: 16 cm)."""
    max_depth: int = 1
    """Octree levels below a base voxel (1: one split into 8 children of half the edge; 0: never split)."""
    num_scales: int = 3
    """Label maps per frame: each pixel keeps its top ``num_scales`` masks by score (the paper: 3)."""
    queue_capacity: int = 4
    """Entries per (voxel, scale) feature queue."""
    merge_threshold: float = 0.85
    """Cosine at or above which an observation merges into its closest queue entry (else a new entry)."""
    split_threshold: float = 0.75
    """A voxel splits when two masks of one scale in one frame have feature cosine below this."""
    split_min_pixels: int = 4
    """Pixels each of the two disagreeing masks needs in a voxel for it to split."""
    feature_precision: str = "f16"
    """Storage precision of queue features: ``"f16"`` or ``"f32"``."""
    depth_min: float = 0.05
    """Depth pixels nearer than this (meters) are not integrated."""
    depth_max: float = 12.0
    """Depth pixels farther than this (meters) are not integrated."""
    instance_alpha: float = 3.0
    """Retrieval map: a mask merges into instance i when cos / max(distance, eps) > alpha (1/m)."""
    instance_distance_eps: float = 0.1
    """Retrieval map: smallest centroid distance (m) used in the merge rule."""
    instance_min_points: int = 20
    """Retrieval map: masks with fewer 3D points are not instance candidates."""
    max_leaves: int | None = None
    """Memory budget: most leaf voxels the map may hold (None or 0: unbounded). When reached the map stops growing:
    new base voxels nearest to the camera are admitted first and the farther ones refused, splits are refused;
    refusals are counted in the integration stats (``budget_refused_*``, ``budget_reached``)."""
    max_feature_bytes: int | None = None
    """Memory budget: most bytes of stored language features (voxel queues and instances; None or 0: unbounded).
    When reached, votes for voxels with no queue yet and new instances are refused and counted; existing ones still
    update."""


@dataclass
class MapperFieldConfig(FieldConfig):
    """The neural field's settings (:class:`~o2vmap.field.config.FieldConfig`) plus whether it runs at all."""

    enabled: bool = True
    """Train the field online. False: a semantic-only map; rendered relevance then comes from measured depth or
    from the first allocated voxel along each ray (see :func:`o2vmap.semantic.render.relevance_samples`)."""


@dataclass
class PerceptionConfig:
    """Segmenter and embedder, built by name when the caller does not inject them."""

    segmenter: str = "mobilesam"
    """Segmenter name for :func:`o2vmap.perception.make_segmenter` (``mobilesam``, ``sam``, ``felzenszwalb``,
    ``gt``)."""
    segmenter_options: dict[str, Any] = _field(default_factory=dict)
    """Keyword arguments of the segmenter's config dataclass."""
    embedder: str = "auto"
    """Embedder name for :func:`o2vmap.perception.make_embedder` (``auto``, ``clip``, ``conse``, ``oracle``)."""
    embedder_options: dict[str, Any] = _field(default_factory=dict)
    """Keyword arguments of the embedder's config dataclass."""
    max_side: int = 0
    """Segment a copy of the image downscaled so its longer side is at most this (masks are resized back with
    nearest neighbour); 0: segment at full resolution."""
    min_mask_area: float = 0.001
    """Masks covering less than this share of the image are dropped before label maps and instances."""
    instance_point_stride: int = 2
    """Every ``stride``-th pixel (in u and v) of a mask back-projects to the instance candidate's 3D points."""
    background: bool = False
    """Run perception in one worker thread so the field's steps do not wait for it; results are integrated in
    frame order (the map after :meth:`~o2vmap.mapper.Mapper.flush` is the same as with synchronous perception)."""
    max_pending: int = 1
    """With ``background``: frames whose perception may still be running before ``add_frame`` waits for the
    oldest (bounds the lag of semantics behind geometry)."""


@dataclass
class QueryConfig:
    """Text queries, relevance and segmentation."""

    negatives: tuple[str, ...] = DEFAULT_NEGATIVES
    """Canonical negative phrases of the LERF relevancy."""
    render_source: Literal["auto", "field", "depth", "voxels"] = "auto"
    """Where per-pixel samples come from: ``field`` (rendered near-surface samples and weights), ``depth`` (the
    back-projected measured depth, one sample of weight 1 per pixel), ``voxels`` (the midpoint of the first
    allocated voxel along each ray); ``auto``: ``depth`` when a depth image is passed, else ``field`` when it is
    enabled, else ``voxels``."""
    segment_rule: Literal["threshold", "instance", "both"] = "threshold"
    """``threshold``: pixels whose relevance reaches the adaptive threshold (see ``segment_ratio``);
    ``instance``: pixels whose surface point lies in the top instance's box; ``both``: both conditions."""
    segment_floor: float = 0.5
    """Absolute relevance floor of ``threshold`` (0.5 = no better than the closest negative phrase)."""
    segment_ratio: float = 0.5
    """Threshold = max(floor, median + ratio * (max - median)) of the relevancy over all observed leaves."""
    instance_box_margin: float = 0.05
    """Meters added on every side of the top instance's box for the ``instance`` rule."""


@dataclass
class MapperConfig:
    """All settings of the online mapper."""

    core: CoreConfig = _field(default_factory=CoreConfig)
    """The Rust voxel map (before the ablation is applied)."""
    field: MapperFieldConfig = _field(default_factory=MapperFieldConfig)
    """The neural field and its online trainer."""
    perception: PerceptionConfig = _field(default_factory=PerceptionConfig)
    """Segmentation and language features."""
    query: QueryConfig = _field(default_factory=QueryConfig)
    """Queries, relevance and segmentation."""
    semantic_every: int = 10
    """Segmentation + embedding + integration run on every ``semantic_every``-th frame (the first included)."""
    field_allocate_stride: int = 4
    """Without the field, every ``stride``-th depth pixel (in u and v) of non-semantic frames allocates voxels."""
    ablation: Literal["full", "no-voting", "no-split"] = "full"
    """``full``; ``no-voting``: last observation wins (``queue_capacity=1, merge_threshold=1.0``: the single entry
    is replaced by every new observation); ``no-split``: voxels never split (``max_depth=0``)."""
    num_threads: int = 0
    """Threads of the core and of torch (0: leave both at their defaults)."""

    def __post_init__(self) -> None:
        """Check the settings (ValueError naming the field)."""
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation: expected one of {', '.join(ABLATIONS)}, got {self.ablation!r}")
        if int(self.semantic_every) < 1:
            raise ValueError(f"semantic_every: expected >= 1, got {self.semantic_every}")
        if int(self.field_allocate_stride) < 1:
            raise ValueError(f"field_allocate_stride: expected >= 1, got {self.field_allocate_stride}")
        if self.query.render_source not in ("auto", "field", "depth", "voxels"):
            raise ValueError(f"query.render_source: unknown source {self.query.render_source!r}")
        if self.query.segment_rule not in ("threshold", "instance", "both"):
            raise ValueError(f"query.segment_rule: unknown rule {self.query.segment_rule!r}")
        if not self.query.negatives:
            raise ValueError("query.negatives: expected at least one negative phrase")
        if not 0.0 <= self.perception.min_mask_area < 1.0:
            raise ValueError(
                f"perception.min_mask_area: expected a share in [0, 1), got {self.perception.min_mask_area}"
            )
        if int(self.perception.instance_point_stride) < 1:
            raise ValueError(
                f"perception.instance_point_stride: expected >= 1, got {self.perception.instance_point_stride}"
            )
        if int(self.perception.max_side) < 0:
            raise ValueError(f"perception.max_side: expected >= 0, got {self.perception.max_side}")

    def core_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``o2vmap._core.VoxelMap`` with the ablation applied.

        ``no-voting`` sets ``queue_capacity=1, merge_threshold=1.0`` (an observation merges only into an identical
        feature, so the one entry is replaced each time: the last observation wins); ``no-split`` sets
        ``max_depth=0``.
        """
        kwargs = asdict(self.core)
        if self.ablation == "no-voting":
            kwargs.update(queue_capacity=1, merge_threshold=1.0)
        elif self.ablation == "no-split":
            kwargs.update(max_depth=0)
        return kwargs

    def replace(self, **changes: Any) -> MapperConfig:
        """A deep copy with top-level fields changed (e.g. ``config.replace(ablation="no-split")``)."""
        out = copy.deepcopy(self)
        for key, value in changes.items():
            if not hasattr(out, key):
                raise TypeError(f"MapperConfig has no field {key!r}")
            setattr(out, key, value)
        out.__post_init__()
        return out

    def to_dict(self) -> dict[str, Any]:
        """All settings as plain JSON-able values (for reports and saved maps)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MapperConfig:
        """Rebuild a config written by :meth:`to_dict` (unknown keys raise TypeError naming them)."""
        from o2vmap.field.config import (
            ColorGridConfig,
            DecoderConfig,
            EncodingConfig,
            MeshConfig,
            OptimConfig,
            RenderConfig,
            SamplingConfig,
            TableConfig,
        )

        data = copy.deepcopy(data)
        fd = data.pop("field", {})
        sub = {
            "tables": TableConfig,
            "encoding": EncodingConfig,
            "decoder": DecoderConfig,
            "color_grid": ColorGridConfig,
            "sampling": SamplingConfig,
            "render": RenderConfig,
            "optim": OptimConfig,
            "mesh": MeshConfig,
        }
        for key, kind in sub.items():
            if key in fd:
                fd[key] = kind(**fd[key])
        if "decoder" in fd:
            fd["decoder"].skips = tuple(fd["decoder"].skips)
        query = data.pop("query", {})
        if "negatives" in query:
            query["negatives"] = tuple(query["negatives"])
        return cls(
            core=CoreConfig(**data.pop("core", {})),
            field=MapperFieldConfig(**fd),
            perception=PerceptionConfig(**data.pop("perception", {})),
            query=QueryConfig(**query),
            **data,
        )

    @classmethod
    def preset(cls, name: str, **changes: Any) -> MapperConfig:
        """A named preset, optionally with top-level fields changed.

        Args:
            name: ``"cpu"`` (this kind of 2-core machine, >= 1 frame/s with perception) or ``"paper"`` (the
                seed's settings, for a GPU).
            **changes: Top-level fields to override (e.g. ``ablation="no-split"``).

        Returns:
            The config.

        Raises:
            ValueError: Unknown preset name.
        """
        if name == "cpu":
            config = _cpu_preset()
        elif name == "paper":
            config = _paper_preset()
        else:
            raise ValueError(f"preset: expected one of {', '.join(PRESETS)}, got {name!r}")
        return config.replace(**changes) if changes else config


def _cpu_preset() -> MapperConfig:
    fc = MapperFieldConfig()
    fc.sampling.num_rays = 512
    fc.optim.iters_per_frame = 3
    fc.optim.first_frame_iters = 30
    fc.color_grid.levels = 0  # perception shares the 2 cores: the grid's ~25% per step does not fit the frame rate
    fc.render.n_coarse = 24
    return MapperConfig(
        core=CoreConfig(feature_precision="f16"),
        field=fc,
        perception=PerceptionConfig(
            segmenter="mobilesam",
            segmenter_options={"points_per_side": 8, "device": "cpu"},
            embedder="conse",
            embedder_options={"device": "cpu"},
            max_side=320,
            background=True,
        ),
        semantic_every=10,
        num_threads=1,  # on a shared 2-core machine, 2 torch threads under contention run up to 40x slower
    )


def _paper_preset() -> MapperConfig:
    fc = MapperFieldConfig(device="cuda")
    fc.sampling.num_rays = 4096
    fc.optim.iters_per_frame = 20
    fc.optim.first_frame_iters = 30
    fc.color_grid.levels = 0  # the paper's field: corner features only
    return MapperConfig(
        core=CoreConfig(voxel_size=0.16, max_depth=1, num_scales=3, feature_precision="f32"),
        field=fc,
        perception=PerceptionConfig(
            segmenter="sam",
            segmenter_options={"points_per_side": 32, "device": "cuda"},
            embedder="clip",
            embedder_options={"model_name": "ViT-B-16", "device": "cuda"},
        ),
        semantic_every=5,
    )
