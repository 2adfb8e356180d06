"""Type stubs of the Rust extension ``o2vmap._core`` (sparse open-vocabulary voxel map).

Conventions: points and directions are ``(N, 3) float32`` C-contiguous arrays; ids are ``int64`` with ``-1`` for
"none"; ragged results are CSR (``offsets`` of length ``R + 1`` into flat arrays). Wrong dtype -> ``TypeError``,
wrong shape / layout / value -> ``ValueError``, unknown id -> ``KeyError``; every message names the argument.
Heavy calls release the GIL and run on the core's thread pool (see :func:`set_num_threads`).
"""

from __future__ import annotations

from os import PathLike
from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str

class O2vFormatError(ValueError):
    """A saved map that is truncated, corrupt, or of another format version."""

def set_num_threads(n: int) -> None:
    """Set the core's worker threads (0 = one per core, or ``$O2V_NUM_THREADS``)."""

def num_threads() -> int:
    """The number of worker threads the core uses."""

class VoxelMap:
    """Sparse voxel octree with shared corners, language feature queues and a retrieval map.

    Ids: base voxel ids (geometry grid, ray traversal), corner ids (feature tables), node ids (semantic octree;
    leaves hold the queues). All are stable and append-only.
    """

    def __init__(
        self,
        voxel_size: float = 0.16,
        max_depth: int = 1,
        feature_dim: int = 512,
        num_scales: int = 3,
        queue_capacity: int = 4,
        merge_threshold: float = 0.85,
        split_threshold: float = 0.75,
        split_min_pixels: int = 4,
        feature_precision: str = "f16",
        depth_min: float = 0.05,
        depth_max: float = 12.0,
        instance_alpha: float = 3.0,
        instance_distance_eps: float = 0.1,
        instance_min_points: int = 20,
    ) -> None: ...
    @property
    def config(self) -> dict[str, Any]:
        """The settings, as constructor keyword arguments."""
    @property
    def voxel_size(self) -> float: ...
    @property
    def num_base_voxels(self) -> int: ...
    @property
    def num_corners(self) -> int: ...
    @property
    def num_nodes(self) -> int: ...
    @property
    def num_leaves(self) -> int: ...

    # ---- octree and corners (map.rs) ----
    def allocate_points(self, points: npt.NDArray[np.float32]) -> int:
        """Allocate the base voxels holding ``points`` (N, 3); non-finite points are skipped. Returns how many new."""
    def corner_lookup(
        self, points: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Trilinear lookup: corner ids (N, 8) (-1 if invalid), weights (N, 8) (sum 1; 0 if invalid), valid (N,).

        Corner ``i`` of a row sits at offset ``(i & 1, (i >> 1) & 1, (i >> 2) & 1)`` of the voxel.
        """
    def leaf_of_points(self, points: npt.NDArray[np.float32]) -> npt.NDArray[np.int64]:
        """Leaf node id holding each point, -1 where no voxel is allocated."""
    def base_of_points(self, points: npt.NDArray[np.float32]) -> npt.NDArray[np.int64]:
        """Base voxel id holding each point, -1 where none is allocated."""
    def split(self, node: int) -> npt.NDArray[np.int64]:
        """Split leaf ``node`` into 8 children (they inherit its queues); returns the children's ids."""
    def leaf_ids(self) -> npt.NDArray[np.int64]:
        """Ids of all current leaf nodes, ascending."""
    def nodes(
        self,
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.uint8],
        npt.NDArray[np.int64],
        npt.NDArray[np.bool_],
    ]:
        """For every node id: centers (M, 3), sizes (M,), depths (M,), base voxel ids (M,), is_leaf (M,)."""
    def base_voxels(
        self,
    ) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        """For every base voxel id: integer keys (B, 3), centers (B, 3), corner ids (B, 8)."""
    def corner_positions(self) -> npt.NDArray[np.float32]:
        """World positions (C, 3) of all corners, indexed by corner id."""

    # ---- ray traversal and sampling (raycast.rs) ----
    def raycast(
        self,
        origins: npt.NDArray[np.float32],
        directions: npt.NDArray[np.float32],
        t_max: npt.NDArray[np.float32],
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Allocated base voxels crossed by each ray ``o + t d``, ``t`` in ``[0, t_max]``, in order.

        3D-DDA over the base grid, clipped to the bounding box of the allocated voxels; at most 65,536 grid
        cells per ray (longer rays are cut). ``t`` is in units of ``|directions[r]|`` (pass unit directions
        for meters). A voxel counts when the ray spends a positive length in it (edge/corner touches do not);
        a zero direction component means the ray lies in cell ``k`` of that axis when
        ``k * s <= o < (k + 1) * s``. Results equal a slab test of every allocated voxel bit for bit (see
        ``o2vmap.reference.raycast``).

        Args:
            origins: (R, 3) float32, finite.
            directions: (R, 3) float32, finite and non-zero; need not be unit length.
            t_max: (R,) float32, finite and >= 0.

        Returns:
            ``(offsets (R+1,) int64, voxel_ids (V,) int64, t_near (V,) float32, t_far (V,) float32)``: ray
            ``r`` crossed base voxels ``voxel_ids[offsets[r]:offsets[r+1]]`` in order of ``t``, entering at
            ``t_near`` and leaving at ``t_far`` (clipped to ``[0, t_max]``, ``t_near < t_far``).

        Raises:
            TypeError: An argument is not a float32 numpy array.
            ValueError: Wrong shape or layout, R differs between arguments, non-finite origins or t_max,
                negative t_max, zero or non-finite directions.
        """
    def sample_rays(
        self,
        origins: npt.NDArray[np.float32],
        directions: npt.NDArray[np.float32],
        t_max: npt.NDArray[np.float32],
        depth: npt.NDArray[np.float32],
        n_stratified: int,
        n_surface: int,
        surface_band: float = 0.05,
        seed: int = 0,
        jitter: bool = True,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Render samples along each ray: ``k`` over the crossed voxels plus ``j`` around the measured depth.

        Stratified: the crossed intervals of :meth:`raycast` are laid end to end (gaps skipped) and cut into
        ``k = n_stratified`` bins of equal length, one sample per bin (uniform in the bin when ``jitter``,
        else at its center); rays crossing no allocated voxel get ``k`` invalid samples. Surface: for
        ``depth[r]`` finite and > 0, ``j = n_surface`` samples stratified in
        ``[(1 - surface_band) d, (1 + surface_band) d]`` (not clipped to ``t_max``); otherwise ``j`` invalid
        samples. Jitter of slot ``q`` on ray ``r`` is a counter-based hash of ``(seed, r, q)``: identical
        across calls, threads and batch layouts with the same ray order.

        Args:
            origins: (R, 3) float32, finite.
            directions: (R, 3) float32, finite and non-zero.
            t_max: (R,) float32, finite and >= 0.
            depth: (R,) float32 in ray-parameter units; 0, negative or NaN means no depth for that ray.
            n_stratified: k >= 0.
            n_surface: j >= 0 (k + j <= 65536).
            surface_band: Relative half-width of the surface band, in [0, 1).
            seed: Seed of the jitter (0 <= seed < 2**64).
            jitter: Jitter within bins (training) or bin centers (deterministic rendering).

        Returns:
            ``(t (R, k+j) float32, valid (R, k+j) bool)``: per row the valid samples first, ascending in
            ``t``, then the invalid ones with ``t = t_max[r]``.

        Raises:
            TypeError: An argument is not a float32 numpy array.
            ValueError: As :meth:`raycast`, plus ``depth`` of another length, ``surface_band`` outside [0, 1),
                more than 65536 samples per ray.
        """

    # ---- feature queues, frame integration, splitting, voting (fusion.rs) ----

    # ---- relevance (relevance.rs) ----

    # ---- retrieval map of instances (instances.rs) ----
    # Merge rule (alpha in 1/m, distance_eps in m): candidate j merges into the best instance i (ties:
    # lowest id) when cos(f_i, f_j) / max(|c_i - c_j|, instance_distance_eps) > instance_alpha, else it
    # opens the next id. Candidates with fewer than max(instance_min_points, 1) points are skipped (id -1).
    # Candidates of one call are processed in order (two masks of one frame may merge into one instance).
    # On merge, with w_j = points x confidence: feature <- normalise(W_i f_i + w_j f_j), weight += w_j,
    # centroid <- point-weighted mean, extent <- union of boxes, first/last frame <- min/max.
    # Instance ids are stable and append-only.
    @property
    def num_instances(self) -> int:
        """Number of instances in the retrieval map."""
    def observe_instances(
        self,
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        point_offsets: npt.NDArray[np.int64],
        points: npt.NDArray[np.float32],
        frame_index: int,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Observe one frame's instance candidates from their 3D points.

        Args:
            mask_features: (M, D) features, D = feature_dim; each row is normalised (zero rows are an error).
            mask_confidence: (M,) finite confidences >= 0.
            point_offsets: (M + 1,) CSR offsets from 0 to N, non-decreasing; mask j owns
                ``points[point_offsets[j]:point_offsets[j + 1]]``.
            points: (N, 3) finite world points in meters.
            frame_index: frame number >= 0.

        A candidate's centroid is the mean of its points; its extent spans the 2nd to 98th percentile per axis
        (linear interpolation, as ``np.quantile``).

        Returns:
            ``(instance_ids (M,) int64, -1 for skipped candidates; merged (M,) bool)``.
        """
    def observe_instance_boxes(
        self,
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        centroids: npt.NDArray[np.float32],
        extents_min: npt.NDArray[np.float32],
        extents_max: npt.NDArray[np.float32],
        point_counts: npt.NDArray[np.int64],
        frame_index: int,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Observe candidates given centroids (M, 3), extents (M, 3) with min <= max, point counts (M,) >= 0.

        Same rule and return value as :meth:`observe_instances`.
        """
    def query_instances(
        self, text_features: npt.NDArray[np.float32], top_k: int
    ) -> tuple[
        npt.NDArray[np.int64],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
    ]:
        """Top ``top_k`` (>= 1) instances per text feature (T, D) by cosine with the normalised text feature.

        Returns:
            ``(ids (T, K) int64, scores (T, K) float32, centroids (T, K, 3), extent_min (T, K, 3),
            extent_max (T, K, 3))`` with K = top_k, sorted by score descending then id ascending; padded with
            id -1, score -inf and NaN boxes when fewer than top_k instances exist.
        """
    def instances(self) -> dict[str, npt.NDArray[Any]]:
        """All instances as a dict of arrays; row i is instance id i.

        Keys: ``ids`` (I,) int64, ``features`` (I, D) float32 (unit norm), ``weights`` (I,) float32,
        ``centroids`` / ``extent_min`` / ``extent_max`` (I, 3) float32, ``point_counts``, ``first_frame``,
        ``last_frame``, ``observations`` (I,) int64.
        """

    # ---- persistence (persist.rs) ----
    def save(self, path: str | PathLike[str]) -> None:
        """Save the whole map atomically (temporary file + rename); the previous file survives any failure."""
    @staticmethod
    def load(path: str | PathLike[str]) -> VoxelMap:
        """Load a saved map; raises :class:`O2vFormatError` for truncated, corrupt or other-version files."""
    def to_bytes(self) -> bytes:
        """The map in the saved-file format."""
    @staticmethod
    def from_bytes(data: bytes) -> VoxelMap:
        """Decode :meth:`to_bytes` output; raises :class:`O2vFormatError` when it is not a valid map."""
