"""Settings of the neural implicit field: tables, encoding, decoders, sampling, optimisation, meshing.

Every setting is a dataclass field with a docstring. The defaults are the **CPU online preset**: per mapped frame
``iters_per_frame = 8`` Adam steps (15 on the first frame) of ``num_rays = 730`` rays with 8 stratified +
8 near-surface samples each, drawn over the pixels with measured depth and, for the color term only, over the
pixels without (``sampling.hole_rays``; their samples and voxels follow an inpainted depth); the tables are
stepped by a row-subset Adam (only the corners a step touches, lr 0.1), the decoders by Adam (lr 0.01); the
color decoder reads phi_c, phi_d, the encoding and a 2-level color hash grid (``color_grid``: 4 and 2 cm cells,
8 features each, stepped by the row-subset Adam at lr 0.02). Held-out views render in two passes (32 coarse
samples, then the training sample distribution around the coarse depth) and are normalised by the accumulated
weight.
``o2vmap bench field`` (7-Scenes kitchen, 640x480, every 2nd of 100 frames, held-out frames 101-110, both cores;
color registered to depth through the depth with the Kinect RGB camera's 2.5 cm offset, held-out targets
too) on an AMD EPYC (Zen 3) 2-core machine, seeds 0-9, 2026-12-17. Held-out PSNR is deterministic per seed and
varies by up to ~1 dB between seeds. Frame rates on this host drifted by 1.4x within minutes that day (the
same run: 1.75 fps, then 2.38 fps for a config 0.89x as costly), so speed is compared in one process:

- this preset: mean 20.24 dB (median 20.27, 19.45-20.68), depth L1 0.065 m; in one process it takes 0.91x
  the time per frame of the previous preset (12 stratified samples, no hole rays), which mapped at 2.06-2.61
  frames per second the session before;
- 12 stratified samples (1.12x the time): mean 20.39 dB (median 20.31, 19.99-21.13), depth L1 0.063 m;
  with the targets of the shared-centre registration (``--no-color-baseline``): 20.18 dB;
- 12 stratified samples, 7 steps (0.99x the time of this preset): mean 20.18 dB (median 20.28);
- the previous preset (12 stratified, no hole rays) on the shared-centre targets: mean 19.995 dB (median
  20.03);
- hole rays cost 1.02x the time per frame (inpainting ~8 ms per frame).

Full runs of this preset (``o2vmap bench field --json``, seed 0): 2.21 mapped frames per second, 20.23 dB,
depth L1 0.065 m against the TSDF peer's 0.226 m (16:50 UTC); 1.21-2.14 frames per second over the ten seed
runs of 16:20-16:31, in the slowest half hour of the host.

The mapper's ``cpu`` and ``paper`` presets (:mod:`o2vmap.config`) keep the field without the grid (and take
this sampling and the hole rays).
On a GPU raise ``iters_per_frame`` (e.g. 20-50) and ``num_rays`` (e.g. 4096).

Every value is checked when a config is built (:mod:`o2vmap.config_schema`): its type and its range are in the
field's type hint (``PositiveInt``: an integer >= 1, ``Share``: a number in [0, 1], ``Range(...)``: the stated
bounds), and a bad one raises a ``ValueError`` naming the key, the value and what is expected.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Annotated, Literal

from o2vmap.config_schema import (
    Checked,
    Device,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    PowerOfTwo,
    Range,
    Share,
)


@dataclass
class TableConfig(Checked):
    """Per-corner feature tables phi_d (geometry) and phi_c (color)."""

    feature_dim: PositiveInt = 32
    """Length of each corner's geometry feature and of its color feature."""
    initial_capacity: PositiveInt = 1024
    """Rows allocated at first; capacity doubles whenever the map has more corners."""
    init_std: NonNegativeFloat = 0.01
    """New rows start as N(0, init_std^2) drawn from a generator seeded by the field seed and the row
    index."""


@dataclass
class EncodingConfig(Checked):
    """Positional encoding of the world point p fed to the decoders with the interpolated feature."""

    kind: Literal["gaussian", "nerf", "none"] = "gaussian"
    """'gaussian': random Fourier features [sin(pB), cos(pB)], B ~ N(0, sigma^2) (fixed, seeded); 'nerf':
    [p, sin(2^k pi p), cos(2^k pi p)] for k < num_frequencies; 'none': no encoding."""
    num_frequencies: NonNegativeInt = 16
    """Number of frequencies (the encoding has 2 * num_frequencies values, plus 3 for 'nerf')."""
    sigma: PositiveFloat = 8.0
    """Standard deviation (radians per meter) of the Gaussian Fourier matrix B."""


@dataclass
class ColorGridConfig(Checked):
    """Optional multi-resolution hash grid of color features finer than the voxel corners (f_c reads both)."""

    levels: NonNegativeInt = 2
    """Number of resolutions (0: no grid, f_c reads the corner features and the encoding only)."""
    cell: PositiveFloat = 0.04
    """Cell edge (meters) of the coarsest level (the corner features already hold 16 / 8 cm detail)."""
    scale: Annotated[float, Range(ge=1)] = 2.0
    """Each level's cells are this many times smaller than the previous level's."""
    features: PositiveInt = 8
    """Feature values per level (f_c's input grows by levels x features)."""
    table_size: Annotated[int, PowerOfTwo()] = 2**17
    """Rows per level (a power of two); cells hash into them."""
    init: NonNegativeFloat = 1e-4
    """Rows start uniform in [-init, init] (near zero: an untrained cell adds next to nothing)."""
    lr: NonNegativeFloat = 0.02
    """Learning rate of the grid rows (row-subset Adam on the rows each step touches)."""


@dataclass
class DecoderConfig(Checked):
    """ConvONet / NICE-SLAM style MLP decoders f_d (occupancy) and f_c (color)."""

    hidden_dim: PositiveInt = 32
    """Width of each hidden layer."""
    num_layers: PositiveInt = 5
    """Number of hidden layers (each Linear + ReLU)."""
    skips: tuple[NonNegativeInt, ...] = (2,)
    """Hidden layers whose input is concatenated with the decoder input (feature + encoding) again; entries
    outside 1 .. num_layers - 1 are ignored (saved configs hold such entries)."""
    color_uses_geometry: bool = True
    """True: f_c also reads the interpolated geometry feature phi_d (input = [phi_c, phi_d, encoding], as the
    shared-feature decoders of ConvONet); the color loss then also shapes phi_d. False: [phi_c, encoding]."""
    occupancy_bias: float = -2.0
    """Initial bias of the occupancy output logit (sigmoid(-2) ~ 0.12: space starts mostly empty)."""


@dataclass
class SamplingConfig(Checked):
    """Pixels per iteration and samples per ray."""

    num_rays: PositiveInt = 730
    """M: pixels sampled per optimisation step (from the current frame and the keyframe window). The CPU
    preset spends its time on more steps of fewer rays: 7 x 730 per frame takes about the time of 5 x 1024
    and gave the better held-out PSNR (see the module docstring); the preset runs 8 x 730."""
    current_fraction: Share = 0.5
    """Share of the M pixels taken from the current frame; the rest come from the keyframe window."""
    hole_rays: bool = True
    """True: pixels without measured depth (about 11% of a 7-Scenes frame: black or glossy surfaces, IR
    shadows) are drawn too, with the color term only (the paper's loss: color over all M rays, depth over
    the rays with a measurement); their samples and voxels follow the inpainted depth of
    :func:`o2vmap.geometry.fill_depth_holes`. False: rays only where depth was measured."""
    n_stratified: NonNegativeInt = 8
    """Stratified samples over the union of the voxel intervals a training ray crosses (core traversal). The
    CPU preset takes 8: 12 gave +0.15 dB held-out PSNR for 1.12x the time per frame (module docstring)."""
    n_surface: NonNegativeInt = 8
    """Samples in [(1 - surface_band) d, (1 + surface_band) d] around the measured depth d."""
    surface_band: Annotated[float, Range(ge=0, lt=1)] = 0.05
    """Relative half width of the near-surface band."""
    truncation: NonNegativeFloat = 0.3
    """Training rays stop at depth + truncation (meters along z) so samples stay near the observed surface."""
    color_min_weight: Share = 1e-3
    """The color decoder runs only at samples whose (detached) ray weight exceeds this (0 = at every valid
    sample); the skipped ones add at most this much each to the rendered color."""
    near: NonNegativeFloat = 0.05
    """Rays start at this z-depth (meters)."""
    far: PositiveFloat = 8.0
    """Rays without a measured depth (rendering) end at this z-depth (meters)."""

    def cross_checks(self) -> Iterable[tuple[str, str]]:
        """``near < far``, and at least one sample per ray."""
        if not self.near < self.far:
            yield "near", f"expected near < far ({self.far:g}), got {self.near:g}"
        if self.n_stratified + self.n_surface < 1:
            yield "n_stratified", "expected n_stratified + n_surface >= 1 (samples per training ray), got 0"


@dataclass
class RenderConfig(Checked):
    """Rendering at arbitrary poses (no measured depth)."""

    n_coarse: PositiveInt = 32
    """Stratified samples over the voxel intervals in the first pass."""
    two_pass: bool = True
    """True: a second pass with the training distribution (SamplingConfig: n_stratified over the voxels up to
    coarse depth + truncation, n_surface in the surface band) around the coarse depth; False: the coarse
    pass only."""
    chunk_rays: PositiveInt = 8192
    """Rays per chunk (bounds memory at any resolution)."""
    normalize: bool = True
    """True: where a pixel's accumulated weight A exceeds ``min_accumulation``, the rendered depth and color
    are D / A and I / A (the expectation given that the ray hits a surface; on trained rays A ~ 1, elsewhere
    it removes the bias of D towards 0); False: the raw sums D and I. Training always uses the raw sums."""
    min_accumulation: Share = 0.3
    """Pixels with A at or below this keep the raw D and I when ``normalize`` is True."""
    background: Literal["mean", "black"] = "mean"
    """Color behind the field where a ray's weight does not reach 1 (pixels that keep the raw sums): the
    unaccounted share ``1 - A`` of such a pixel's color is filled with this. 'mean': the mean color of the
    mapped pixels (:attr:`o2vmap.field.trainer.FieldTrainer.background_color`); 'black': nothing (the raw
    sum I). Training always uses the raw sums."""
    keep_samples: PositiveInt = 4
    """Per pixel, how many highest-weight samples (points, t, weights) are returned for semantic rendering."""


@dataclass
class OptimConfig(Checked):
    """Online optimisation."""

    iters_per_frame: PositiveInt = 8
    """Adam steps per mapped frame (CPU preset; raise on a GPU)."""
    first_frame_iters: PositiveInt = 15
    """Adam steps on the very first frame (the map starts empty)."""
    lr_tables: NonNegativeFloat = 0.1
    """Learning rate of the corner feature tables."""
    lr_decoders: NonNegativeFloat = 0.01
    """Learning rate of the decoders (and of the encoding, if learnable)."""
    row_adam: bool = True
    """True: the tables are optimised by :class:`o2vmap.field.rows.RowAdam` on the rows each step touches
    (lazy Adam, cost independent of the map size); False: plain ``torch.optim.Adam`` over the whole tables
    (every row's moments decay and it keeps moving on momentum each step)."""
    lambda_color: NonNegativeFloat = 0.2
    """lambda_c: weight of the color term of the loss."""
    keyframe_every: PositiveInt = 5
    """Every keyframe_every-th mapped frame becomes a keyframe (the first frame always does)."""
    window: NonNegativeInt = 5
    """Keyframes mixed into each batch: the newest plus random earlier ones (seeded)."""
    max_keyframes: PositiveInt = 200
    """Keyframes kept in memory (oldest dropped beyond this)."""
    keyframe_pixels: PositiveInt | None = 16384
    """Pixels a keyframe keeps for the window's draws: a seeded uniform subset of its sampled pixels (None: all of
    them). Stored compactly (9 bytes a pixel: uint16 u, v and depth, uint8 color), 16384 pixels are 0.15 MB a
    keyframe, 29.5 MB for 200 (in memory and in the run folder); a whole 640x480 frame would be 2.8 MB (7.4 MB as
    the float arrays kept before). On ``o2vmap bench field`` (seed 0, one thread; 10 keyframes, each drawn about
    12,000 times) held-out PSNR / depth L1 were 20.20 dB / 6.63 cm with all pixels, 20.36 dB / 6.36 cm with 32768
    and 20.73 dB / 6.23 cm with 16384: no loss within the benchmark's seed-to-seed spread."""
    allocate_stride: PositiveInt = 4
    """Back-project every allocate_stride-th pixel (in u and v) of a frame's depth to allocate voxels."""


@dataclass
class MeshConfig(Checked):
    """Marching cubes inside allocated voxels."""

    subdivisions: PositiveInt = 8
    """Grid points per voxel edge (grid step = voxel_size / subdivisions)."""
    level: Annotated[float, Range(gt=0, lt=1)] = 0.5
    """Occupancy iso-level."""
    chunk_points: PositiveInt = 262144
    """Grid points evaluated per chunk."""


@dataclass
class FieldConfig(Checked):
    """All settings of the neural field and its online trainer."""

    tables: TableConfig = field(default_factory=TableConfig)
    """Corner feature tables."""
    encoding: EncodingConfig = field(default_factory=EncodingConfig)
    """Positional encoding."""
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    """Decoder MLPs."""
    color_grid: ColorGridConfig = field(default_factory=ColorGridConfig)
    """Fine color features (hash grid) read by f_c."""
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    """Training rays and samples."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """Rendering at arbitrary poses."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Online optimisation."""
    mesh: MeshConfig = field(default_factory=MeshConfig)
    """Mesh extraction."""
    device: Device = "cpu"
    """Torch device of the tables and decoders ('cpu', 'cuda', 'cuda:0', ...)."""
    seed: Annotated[int, Range(ge=0, le=2**63 - 1)] = 0
    """Seed of every random choice (init, encoding matrix, pixels, sample jitter, keyframe picks)."""
