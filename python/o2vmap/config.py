"""Settings of the :class:`~o2vmap.mapper.Mapper`: core map, field, perception, queries; presets and ablations.

Every setting is a dataclass field with a docstring. :meth:`MapperConfig.preset` gives the two named presets:

- ``cpu``: runs a 2-core machine without a GPU at >= 1 mapped frame per second including perception (MobileSAM
  with an 8x8 point grid on a downscaled image padded to a square as SAM was trained, its encoder in int8, ConSE
  features in onnxruntime, a
  light field schedule, perception in a worker
  thread on the frames that add surface not seen well yet, never waited for: a newer frame that adds more
  replaces the one waiting; one thread per loop);
- ``paper``: the O2V-Mapping seed's settings (16 cm voxels split once to 8 cm, 3 scales, SAM + CLIP, semantics
  every 5th frame) for a GPU.

Both presets keep the core's other defaults; the default split depth (:attr:`CoreConfig.max_depth` 3, to 2 cm at
object boundaries) is finer than the paper's single split, which the ``paper`` preset keeps.

``ablation`` maps the paper's ablations onto core settings (see :meth:`MapperConfig.core_kwargs`).

Every value is typed and checked when a config is built (:mod:`o2vmap.config_schema`): a field's type hint holds
its type and range (``PositiveInt``: an integer >= 1; ``Share``: a number in [0, 1]; ``Range(...)``: the stated
bounds, for the core the ones the Rust ``MapConfig`` checks), and a bad value raises a ``ValueError`` naming the
dotted key, the value and what is expected. Perception backends are chosen by name and keep their own typed
settings (:class:`PerceptionConfig`).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from dataclasses import field as _field
from typing import Annotated, Any, Literal

from o2vmap.config_schema import (
    Checked,
    ConfigError,
    Cosine,
    MinLength,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    Range,
    Share,
    build,
    validate,
)
from o2vmap.field.config import FieldConfig
from o2vmap.perception.config import (
    EMBEDDER_CONFIGS,
    EMBEDDER_NAMES,
    SEGMENTER_CONFIGS,
    SEGMENTER_NAMES,
    ClipConfig,
    ConseConfig,
    EmbedderName,
    EmbedderSettings,
    MobileSamConfig,
    SamConfig,
    SegmenterName,
    SegmenterSettings,
)
from o2vmap.perception.relevancy import DEFAULT_NEGATIVES

ABLATIONS: tuple[str, ...] = ("full", "no-voting", "no-split")
"""Names accepted by :attr:`MapperConfig.ablation`."""

PRESETS: tuple[str, ...] = ("cpu", "paper")
"""Names accepted by :meth:`MapperConfig.preset`."""

UInt32 = Annotated[int, Range(ge=0, le=2**32 - 1)]
"""An integer the core stores in 32 unsigned bits."""


@dataclass
class CoreConfig(Checked):
    """Settings of the Rust ``VoxelMap`` (keyword arguments of its constructor; ranges as the core checks them)."""

    voxel_size: Annotated[float, Range(gt=0.001, le=100)] = 0.16
    """Edge of a base voxel in meters (the paper: 16 cm)."""
    max_depth: Annotated[int, Range(ge=0, le=6)] = 3
    """Octree levels below a base voxel (1: one split into 8 children of half the edge, the paper's 8 cm; 0: never
    split). Default 3: down to 2 cm leaves, only where masks disagree (object boundaries): with ground-truth masks
    and oracle features at 160x120 the built-in scenes render 0.92-0.96 mean IoU against 0.79-0.93 at depth 1, for
    1.3-1.5x the leaves and map bytes (2.1-2.2x with MobileSAM's ragged masks; benchmarks/results/README.md)."""
    num_scales: Annotated[int, Range(ge=1, le=16)] = 3
    """Label maps per frame: each pixel keeps its top ``num_scales`` masks by score (the paper: 3)."""
    queue_capacity: Annotated[int, Range(ge=1, le=64)] = 4
    """Entries per (voxel, scale) feature queue."""
    merge_threshold: Cosine = 0.85
    """Cosine at or above which an observation merges into its closest queue entry (else a new entry)."""
    split_threshold: Cosine = 0.75
    """A voxel splits when two masks of one scale in one frame have feature cosine below this."""
    split_min_pixels: UInt32 = 2
    """Pixels each of the two disagreeing masks needs in a voxel for it to split (small leaves at boundaries hold
    few pixels of a 160x120 frame)."""
    feature_precision: Literal["f16", "f32"] = "f16"
    """Storage precision of queue features: ``"f16"`` or ``"f32"``."""
    depth_min: NonNegativeFloat = 0.05
    """Depth pixels nearer than this (meters) are not integrated."""
    depth_max: PositiveFloat = 12.0
    """Depth pixels farther than this (meters) are not integrated; more than ``depth_min``."""
    instance_alpha: NonNegativeFloat = 3.0
    """Retrieval map: a mask merges into instance i when cos / max(distance, eps) > alpha (1/m)."""
    instance_distance_eps: PositiveFloat = 0.1
    """Retrieval map: smallest centroid distance (m) used in the merge rule."""
    instance_min_points: UInt32 = 20
    """Retrieval map: masks with fewer 3D points are not instance candidates."""
    max_leaves: NonNegativeInt | None = None
    """Memory budget: most leaf voxels the map may hold (None or 0: unbounded). When reached the map stops growing:
    new base voxels nearest to the camera are admitted first and the farther ones refused, splits are refused;
    refusals are counted in the integration stats (``budget_refused_*``, ``budget_reached``)."""
    max_feature_bytes: NonNegativeInt | None = None
    """Memory budget: most bytes of stored language features (voxel queues and instances; None or 0: unbounded).
    When reached, votes for voxels with no queue yet and new instances are refused and counted; existing ones still
    update."""

    def cross_checks(self) -> Iterable[tuple[str, str]]:
        """``depth_min < depth_max``."""
        if not self.depth_min < self.depth_max:
            yield "depth_min", f"expected depth_min < depth_max ({self.depth_max:g}), got {self.depth_min:g}"


@dataclass
class MapperFieldConfig(FieldConfig):
    """The neural field's settings (:class:`~o2vmap.field.config.FieldConfig`) plus whether it runs at all."""

    enabled: bool = True
    """Train the field online. False: a semantic-only map; rendered relevance then comes from measured depth or
    from the first allocated voxel along each ray (see :func:`o2vmap.semantic.render.relevance_samples`)."""


@dataclass
class RayConfig(Checked):
    """The pool of Ray actors that perceives frames with ``perception.executor = "ray"`` (the ``ray`` extra).

    See :class:`o2vmap.executors.ray_pool.RayPerceptionExecutor`.
    """

    address: Annotated[str, MinLength(1)] | None = None
    """Cluster to join: ``"host:port"`` or ``"ray://host:port"`` of a running cluster, ``"auto"`` (the one on this
    machine), or None: ``ray.init``'s own rule (``$RAY_ADDRESS``, else a cluster started with ``ray start`` on this
    machine, else a new local cluster that :meth:`~o2vmap.mapper.Mapper.close` shuts down). A process that is already
    connected to Ray (``ray.init`` called before) keeps its connection."""
    actors: PositiveInt = 1
    """Actors in the pool; each loads the segmenter and the embedder once and perceives one frame at a time."""
    num_cpus: NonNegativeFloat = 1.0
    """CPUs Ray reserves for each actor (Ray sets the actor's ``OMP_NUM_THREADS`` from it)."""
    num_gpus: NonNegativeFloat = 0.0
    """GPUs Ray reserves for each actor (fractions share a GPU; set the backends' ``device`` to ``cuda``)."""
    max_in_flight: PositiveInt | None = None
    """Most frames submitted and not yet perceived (queued for a free actor or running); a further frame waits in
    ``add_frame`` until one finishes (backpressure). None: two per actor."""
    max_retries: NonNegativeInt = 2
    """Times a frame is sent again after its actor died (killed, out of memory); the dead actor is replaced each
    time. A frame whose actor died ``1 + max_retries`` times is skipped and counted, not integrated."""
    start_timeout: PositiveFloat = 600.0
    """Seconds to wait for the actors to load their models (e.g. while an autoscaling cluster adds nodes)."""

    def in_flight_limit(self) -> int:
        """:attr:`max_in_flight`, or two per actor when it is None."""
        return self.max_in_flight if self.max_in_flight is not None else 2 * self.actors


@dataclass
class NoveltyConfig(Checked):
    """The novelty rule of ``perception.schedule = "novelty"`` (:mod:`o2vmap.semantic.schedule`).

    It perceives the frames that see surface no perceived frame has seen well. A frame's novelty is the share of
    its image (cells of a ``stride`` pixel grid) whose measured depth lands in a base voxel that no perceived frame saw yet, or saw only from farther than ``distance_ratio`` times this
    frame's distance, or only at an incidence angle above ``max_angle_deg`` while this frame sees it below.
    """

    threshold: Share = 0.2
    """Perceive a frame when at least this share of its image is new."""
    min_gap: PositiveInt = 3
    """At least this many frames after the last perceived one before the next (1: consecutive frames may be
    perceived)."""
    max_gap: NonNegativeInt = 30
    """Perceive a frame with measured depth at the latest this many frames after the last perceived one, new or
    not (0: no maximum); at least ``min_gap``."""
    distance_ratio: Annotated[float, Range(ge=1)] = 2.0
    """A voxel seen only from farther than this times the new frame's distance to it counts as new."""
    max_angle_deg: Annotated[float, Range(gt=0, le=90)] = 75.0
    """A voxel seen only at an incidence angle (viewing ray to surface normal) above this counts as new to a frame
    that sees it below this angle."""
    stride: PositiveInt = 8
    """Pixel grid step of the points the novelty is measured on (a 640x480 frame at 8: 4800 points)."""

    def cross_checks(self) -> Iterable[tuple[str, str]]:
        """``max_gap`` is 0 or at least ``min_gap``."""
        if self.max_gap and self.max_gap < self.min_gap:
            yield "max_gap", f"expected 0 or >= min_gap ({self.min_gap}), got {self.max_gap}"


@dataclass
class PerceptionConfig(Checked):
    """Segmenter and embedder, chosen by name, built from their typed settings unless the caller injects them.

    ``segmenter`` / ``embedder`` name the backends; ``segmenters.<name>`` / ``embedders.<name>`` hold each
    backend's settings (e.g. ``--set perception.segmenter=felzenszwalb --set
    perception.segmenters.felzenszwalb.scale=300``). Settings of the backends not chosen are kept but unused.
    """

    segmenter: SegmenterName = "mobilesam"
    """Segmenter backend: ``mobilesam``, ``sam``, ``felzenszwalb`` or ``gt`` (ground-truth instance masks; no
    settings)."""
    embedder: EmbedderName = "auto"
    """Embedder backend: ``auto`` (``clip`` when open_clip weights are found locally, else ``conse``), ``clip``,
    ``conse`` or ``oracle`` (SIMULATED features from ground truth)."""
    segmenters: SegmenterSettings = _field(default_factory=SegmenterSettings)
    """Settings of each segmenter backend, by name (``perception.segmenters.mobilesam.points_per_side``, ...)."""
    embedders: EmbedderSettings = _field(default_factory=EmbedderSettings)
    """Settings of each embedder backend, by name (``perception.embedders.clip.model_name``, ...)."""
    max_side: NonNegativeInt = 0
    """Segment a copy of the image downscaled so its longer side is at most this (masks are resized back with
    nearest neighbour); 0: segment at full resolution."""
    min_mask_area: Annotated[float, Range(ge=0, lt=1)] = 0.001
    """Masks covering less than this share of the image (in [0, 1)) are dropped before label maps and
    instances (segmenter fragments; the ``gt`` segmenter's masks are all kept)."""
    instance_point_stride: PositiveInt = 2
    """Every ``stride``-th pixel (in u and v) of a mask back-projects to the instance candidate's 3D points."""
    background: bool = False
    """Run perception in one worker thread so the field's steps do not wait for it; results are integrated in
    frame order (the map after :meth:`~o2vmap.mapper.Mapper.flush` is the same as with synchronous perception)."""
    max_pending: NonNegativeInt = 1
    """With ``background``: frames whose perception may still be running before ``add_frame`` waits for the
    oldest (bounds the lag of semantics behind geometry). With ``when_busy = "replace"``: frames that may wait
    for perception to start behind the ones running."""
    schedule: Literal["every", "novelty"] = "every"
    """Which frames are perceived: ``every``: every ``semantic_every``-th frame (the first included);
    ``novelty``: the frames that add surface not seen well yet (``novelty``). The decision, its reason and the
    frame's novelty are in each frame's stats (``perception``, ``novelty``) and the run log."""
    novelty: NoveltyConfig = _field(default_factory=NoveltyConfig)
    """Thresholds of the ``novelty`` schedule."""
    when_busy: Literal["wait", "replace"] = "wait"
    """With ``background``, when a frame is to be perceived and ``max_pending`` frames already wait: ``wait``:
    ``add_frame`` waits for the oldest (the map does not depend on timing); ``replace``: ``add_frame`` never
    waits: the new frame replaces the waiting frame (not started yet) it adds more than, else it is not
    perceived (``busy``)."""
    max_lag: NonNegativeInt = 0
    """With ``background`` and ``when_busy = "replace"``: ``add_frame`` waits for the oldest frame in perception
    while it is more than this many frames behind the new one (0: never waits). Bounds how far semantics trail
    geometry, so a stream faster than perception still has a frame perceived every ``max_lag`` frames or so (the
    one the novelty rule picked among them) instead of the few perception finishes while the field runs ahead."""
    executor: Literal["thread", "ray"] = "thread"
    """Where perception runs: ``thread`` (in the calling thread, or in one worker thread with ``background``) or
    ``ray`` (a pool of Ray actors, :attr:`ray`; with ``background`` the field's steps overlap it, and several actors
    perceive several frames at once when ``max_pending`` lets that many frames wait). Results are integrated in frame
    order either way: deterministic backends give the same map."""
    ray: RayConfig = _field(default_factory=RayConfig)
    """The Ray actor pool (used with ``executor = "ray"``)."""

    def segmenter_config(self) -> Any:
        """The chosen segmenter's settings (None for ``gt``)."""
        return self.segmenters.of(self.segmenter)

    def segmenter_kwargs(self) -> dict[str, Any]:
        """The chosen segmenter's settings as keyword arguments of ``make_segmenter(self.segmenter, ...)``."""
        chosen = self.segmenter_config()
        return {} if chosen is None else asdict(chosen)

    def embedder_kwargs(self) -> dict[str, Any]:
        """The chosen embedder's settings as keyword arguments of ``make_embedder(self.embedder, ...)``.

        For ``auto``: the ``clip`` settings plus the ``conse`` ones ``clip`` does not have (``make_embedder``
        takes one value per field; :func:`o2vmap.perception.build_embedder` takes both sets as they are).
        """
        if self.embedder == "auto":
            return asdict(self.embedders.conse) | asdict(self.embedders.clip)
        return asdict(self.embedders.of(self.embedder))

    @classmethod
    def upgrade_dict(cls, data: dict[str, Any]) -> dict[str, Any]:
        """Rewrite the older form (``segmenter_options`` / ``embedder_options`` dicts) into per-backend settings.

        Run folders written before the typed backend settings keep loading: ``segmenter_options`` become the
        fields of ``segmenters.<segmenter>``, ``embedder_options`` those of ``embedders.<embedder>`` (for
        ``auto``: each field goes to ``clip`` and / or ``conse``, whichever has it).

        Raises:
            ConfigError: Options for ``gt`` or fields the backend does not have (naming the key).
        """
        data = dict(data)
        if "segmenter_options" in data:
            options = data.pop("segmenter_options")
            name = data.get("segmenter", cls.segmenter)
            _move_options(data, "segmenter_options", options, "segmenters", {name: SEGMENTER_CONFIGS.get(name)}, name)
        if "embedder_options" in data:
            options = data.pop("embedder_options")
            name = data.get("embedder", cls.embedder)
            kinds = dict(zip(("clip", "conse"), EMBEDDER_CONFIGS["auto"], strict=True)) if name == "auto" else None
            if kinds is None:
                kinds = {name: EMBEDDER_CONFIGS[name][0] if name in EMBEDDER_CONFIGS else None}
            _move_options(data, "embedder_options", options, "embedders", kinds, name)
        return data


def _move_options(
    data: dict[str, Any], old_key: str, options: Any, table: str, kinds: dict[str, type | None], name: str
) -> None:
    """Put the old free-form ``options`` of backend ``name`` into ``data[table][<each backend in kinds>]``."""
    if not isinstance(options, dict):
        raise ConfigError(old_key, f"expected a mapping of the backend's settings, got {options!r}")
    if not options:
        return
    if name not in (SEGMENTER_NAMES if table == "segmenters" else EMBEDDER_NAMES):
        return  # the name check reports it
    sections = data.setdefault(table, {})
    if not isinstance(sections, dict):
        raise ConfigError(table, f"expected a section, got {sections!r}")
    for key, value in options.items():
        owners = [b for b, kind in kinds.items() if kind is not None and key in {f.name for f in fields(kind)}]
        if not owners:
            raise ConfigError(f"{old_key}.{key}", f"not a setting of the {name} {table[:-1]}")
        for backend in owners:
            section = sections.setdefault(backend, {})
            if isinstance(section, dict):
                section[key] = value


@dataclass
class QueryConfig(Checked):
    """Text queries, relevance and segmentation."""

    negatives: Annotated[tuple[Annotated[str, MinLength(1)], ...], MinLength(1)] = DEFAULT_NEGATIVES
    """Canonical negative phrases of the LERF relevancy (at least one, none empty)."""
    render_source: Literal["auto", "field", "depth", "voxels"] = "auto"
    """Where per-pixel samples come from: ``field`` (rendered near-surface samples and weights), ``depth`` (the
    back-projected measured depth, one sample of weight 1 per pixel), ``voxels`` (the midpoint of the first
    allocated voxel along each ray); ``auto``: ``depth`` when a depth image is passed, else ``field`` when it is
    enabled, else ``voxels``."""
    segment_rule: Literal["threshold", "instance", "both"] = "threshold"
    """``threshold``: pixels whose relevance reaches the adaptive threshold (see ``segment_ratio``);
    ``instance``: pixels whose surface point lies in the top instance's box; ``both``: both conditions."""
    segment_floor: Share = 0.5
    """Absolute relevance floor of ``threshold`` (0.5 = no better than the closest negative phrase)."""
    segment_ratio: Share = 0.5
    """Threshold = max(floor, median + ratio * (max - median)) of the relevancy over all observed leaves."""
    instance_box_margin: NonNegativeFloat = 0.05
    """Meters added on every side of the top instance's box for the ``instance`` rule."""


@dataclass
class MapperConfig(Checked):
    """All settings of the online mapper.

    Every value is checked when the config is built (and again by :meth:`validate`, e.g. when the
    :class:`~o2vmap.mapper.Mapper` is built from a config changed in place): a bad one raises a ``ValueError``
    naming its dotted key, the value and what is expected.
    """

    core: CoreConfig = _field(default_factory=CoreConfig)
    """The Rust voxel map (before the ablation is applied)."""
    field: MapperFieldConfig = _field(default_factory=MapperFieldConfig)
    """The neural field and its online trainer."""
    perception: PerceptionConfig = _field(default_factory=PerceptionConfig)
    """Segmentation and language features."""
    query: QueryConfig = _field(default_factory=QueryConfig)
    """Queries, relevance and segmentation."""
    semantic_every: PositiveInt = 10
    """With ``perception.schedule = "every"``: segmentation + embedding + integration run on every
    ``semantic_every``-th frame (the first included)."""
    field_allocate_stride: PositiveInt = 4
    """Without the field, every ``stride``-th depth pixel (in u and v) of non-semantic frames allocates voxels."""
    ablation: Literal["full", "no-voting", "no-split"] = "full"
    """``full``; ``no-voting``: last observation wins (``queue_capacity=1, merge_threshold=1.0``: the single entry
    is replaced by every new observation); ``no-split``: voxels never split (``max_depth=0``)."""
    num_threads: Annotated[int, Range(ge=0, le=4096)] = 0
    """Threads of the core, of torch and of OpenCV (0: leave them at their defaults); onnxruntime perception
    sessions take torch's count unless their own settings say otherwise."""

    def validate(self) -> MapperConfig:
        """Check every value again (after changes in place); returns the config.

        Raises:
            ValueError: A bad value (:class:`~o2vmap.config_schema.ConfigError`, naming its dotted key).
        """
        validate(self)
        return self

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
            if key not in {f.name for f in fields(out)}:
                raise TypeError(f"MapperConfig has no field {key!r}")
            setattr(out, key, value)
        return out.validate()

    def to_dict(self) -> dict[str, Any]:
        """All settings as plain JSON-able values (for reports and saved maps)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MapperConfig:
        """Rebuild a config written by :meth:`to_dict`, or its older form (run folders of earlier versions).

        The older form has ``perception.segmenter_options`` / ``embedder_options`` dicts (see
        :meth:`PerceptionConfig.upgrade_dict`).

        Raises:
            ValueError: An unknown key or a bad value (:class:`~o2vmap.config_schema.ConfigError`, naming its
                dotted key).
        """
        return build(cls, copy.deepcopy(data))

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
            # padded to a square as SAM was trained, the encoder in int8 (bench perception --variants enc-int8:
            # 0.961 / 0.960 matched IoU to the float model on 7-Scenes, 1.005 of the mask count). Not unpadded,
            # although a quarter cheaper on 4:3 frames: on the simulated workshop (seed 23, 60 frames) the same
            # perceived frames gave 0.41 of the previous pipeline's mean IoU unpadded in float, 0.77 unpadded in
            # int8, 0.99 padded in int8 (benchmarks/results/online_bench.md)
            segmenters=SegmenterSettings(
                mobilesam=MobileSamConfig(points_per_side=8, device="cpu", pad_to_square=True, encoder_int8=True)
            ),
            embedder="conse",
            embedders=EmbedderSettings(conse=ConseConfig(device="cpu")),
            max_side=320,
            background=True,
            max_pending=1,
            schedule="novelty",
            novelty=NoveltyConfig(threshold=0.2, min_gap=3, max_gap=30),
            when_busy="replace",
        ),
        semantic_every=10,  # the every-n-th rule's n, when perception.schedule is set to "every"
        # 2 cores: the mapping loop (field steps, integration) and the perception worker get one thread each:
        # torch's process-wide pool, the core's rayon pool, OpenCV's pool and the onnxruntime sessions (their
        # threads default to torch's count) all at 1. On a shared 2-core machine, 2 torch threads under
        # contention run up to 40x slower.
        num_threads=1,
    )


def _paper_preset() -> MapperConfig:
    fc = MapperFieldConfig(device="cuda")
    fc.sampling.num_rays = 4096
    fc.optim.iters_per_frame = 20
    fc.optim.first_frame_iters = 30
    fc.color_grid.levels = 0  # the paper's field: corner features only
    return MapperConfig(
        core=CoreConfig(voxel_size=0.16, max_depth=1, split_min_pixels=4, num_scales=3, feature_precision="f32"),
        field=fc,
        perception=PerceptionConfig(
            segmenter="sam",
            segmenters=SegmenterSettings(
                mobilesam=MobileSamConfig(device="cuda"),
                sam=SamConfig(points_per_side=32, device="cuda"),
            ),
            embedder="clip",
            embedders=EmbedderSettings(
                clip=ClipConfig(model_name="ViT-B-16", device="cuda"), conse=ConseConfig(device="cuda")
            ),
        ),
        semantic_every=5,
    )
