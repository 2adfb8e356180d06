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

def hash_grid_corners(
    points: npt.NDArray[np.float32], cell_sizes: list[float], table_size: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """Spatial-hash corners of ``points`` (P, 3) on every level (cell edges ``cell_sizes`` in meters).

    Row of corner ``c`` (offset ``(c >> 2 & 1, c >> 1 & 1, c & 1)`` cells) on level ``l``:
    ``l * table_size + (x * 1 + y * 2654435761 + z * 805459861) mod table_size`` over the integer corner
    coordinates (wrapping int64 arithmetic); weights are trilinear (``frac`` computed in float64).

    Returns:
        ``(rows (U,) int64 distinct ascending, local (P, L, 8) int64 indices into rows, weights (P, L, 8)
        float32)``.

    Raises:
        ValueError: ``table_size`` not a power of two, no or non-positive cell sizes, non-finite points.
    """

def scatter_weighted_rows(
    local: npt.NDArray[np.int64], weights: npt.NDArray[np.float32], grad: npt.NDArray[np.float32], num_rows: int
) -> npt.NDArray[np.float32]:
    """Backward of the per-level weighted corner sums.

    Args:
        local: ``(P, L, 8)`` row indices in ``[0, num_rows)``.
        weights: ``(P, L, 8)`` corner weights.
        grad: ``(P, L, F)`` gradient of each point's per-level feature.
        num_rows: Rows of the result.

    Returns:
        ``(num_rows, F)`` with ``out[local[p, l, c]] += weights[p, l, c] * grad[p, l]``.
    """

def row_adam_step(
    values: npt.NDArray[np.float32],
    exp_avg: npt.NDArray[np.float32],
    exp_avg_sq: npt.NDArray[np.float32],
    steps: npt.NDArray[np.int64],
    rows: npt.NDArray[np.int64],
    grads: npt.NDArray[np.float32],
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    advance: bool,
) -> None:
    """One lazy-Adam update, in place, of ``rows`` (U,) of ``values`` (N, W) with ``grads`` (U, W).

    ``exp_avg`` / ``exp_avg_sq`` (N, W) are the moments and ``steps`` (N,) the per-row step counts
    (incremented first when ``advance``; pass False for further tables that share the counts). Rows must be
    distinct. The update is torch Adam's (no weight decay) with each row's own step count.

    Raises:
        ValueError: Shapes disagree, a row is out of range or repeated, a used step count is not positive.
    """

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
        max_leaves: int | None = None,
        max_feature_bytes: int | None = None,
    ) -> None:
        """A new empty map. Integer arguments must be integers (TypeError naming them) in range (ValueError).

        ``max_leaves`` / ``max_feature_bytes`` are the memory budget (None or 0: unbounded): most leaf nodes, and
        most bytes of stored language features (queue blocks x ``queue_capacity`` x ``feature_dim`` x 2 (f16) or 4
        (f32), plus instances x ``feature_dim`` x 4). When one is reached the map stops growing and keeps updating
        what it holds (ids are append-only, nothing is evicted): new base voxels are admitted nearest to the
        camera first and the farther ones refused, splits (7 leaves, and the blocks the children inherit) are
        refused (the leaf takes the votes whole), new queues are admitted by descending vote weight, new instances
        are refused once the bytes are spent. Each refusal is counted in the integration stats (``budget_*``).
        The budget is a runtime limit, not saved with the map (see :meth:`set_budget`).
        """
    @property
    def config(self) -> dict[str, Any]:
        """The settings, as constructor keyword arguments."""
    def set_budget(self, max_leaves: int | None = None, max_feature_bytes: int | None = None) -> None:
        """Set the memory budget (None or 0: unbounded), e.g. after :meth:`load`; nothing already held is removed."""
    def budget(self) -> dict[str, Any]:
        """Where the map stands against its budget.

        Keys: ``leaves``, ``max_leaves`` (None = unbounded), ``feature_bytes``, ``max_feature_bytes``, ``full``
        (no room for one more base voxel or one more queue block).
        """
    def memory_bytes(self) -> dict[str, int]:
        """Heap bytes of the map's parts, with the budget's measure.

        Keys: ``octree`` (approximate: arrays and hash indexes at capacity), ``queues`` (feature rows, weights,
        frames, slot table), ``instances``, ``total``; plus ``feature_bytes`` (the budget's measure) and
        ``observed_leaves`` (leaves with at least one queue).
        """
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
    def allocate_points(self, points: npt.NDArray[np.float32], origin: npt.NDArray[np.float32] | None = None) -> int:
        """Allocate the base voxels holding ``points`` (N, 3); non-finite points are skipped. Returns how many new.

        Within ``max_leaves``: when not all new voxels fit, those nearest to ``origin`` (3,) float32 (the camera
        center) are allocated, else the first ones in point order.
        """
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
        """Split leaf ``node`` into 8 children (they inherit its queues); returns the children's ids.

        Raises:
            KeyError: unknown ``node``. ValueError: not a leaf, at ``max_depth``, or beyond the memory budget.
        """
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
            n_stratified: k >= 0 (a negative value is a ValueError naming it).
            n_surface: j >= 0 (k + j <= 65536).
            surface_band: Relative half-width of the surface band, in [0, 1).
            seed: Seed of the jitter (0 <= seed < 2**64; outside: ValueError naming ``seed``).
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
    def integrate_frame(
        self,
        depth: npt.NDArray[np.float32],
        K: npt.NDArray[np.float32],
        T_wc: npt.NDArray[np.float32],
        label_maps: npt.NDArray[np.int32],
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        frame_index: int,
    ) -> dict[str, int]:
        """Integrate one RGB-D frame's depth and masks: back-project, allocate, split, vote.

        Camera: OpenCV pinhole (x right, y down, z forward); pixel ``(u, v)`` (column, row) is centred at
        integer ``(u, v)``, so it back-projects to ``((u - cx) / fx * z, (v - cy) / fy * z, z)``, then to
        ``R p + t``. Pixels are grouped into ``(leaf, scale, mask)`` pairs; a leaf that can still split and
        receives, at one scale, two masks each with >= ``split_min_pixels`` pixels whose features have cosine
        < ``split_threshold`` splits (children inherit its queues) and its pixels are regrouped into the
        children, down to ``max_depth``. Then each pair casts one vote of weight
        ``count * mask_confidence[mask]`` (see :meth:`queue`).

        Args:
            depth: ``(H, W)`` float32 depth in meters; NaN/inf, <= 0 and out-of-range pixels are skipped and
                counted.
            K: ``(3, 3)`` float32 ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (fx, fy > 0, zero skew).
            T_wc: ``(4, 4)`` float32 rigid camera-to-world transform.
            label_maps: ``(S, H, W)`` int32 mask ids per scale (``S = num_scales``), -1 = none, ids < M.
            mask_features: ``(M, D)`` float32 finite non-zero mask features (normalised internally).
            mask_confidence: ``(M,)`` float32 finite confidences >= 0.
            frame_index: Frame number stored as the queues' last-seen frame.

        Returns:
            Stats: ``pixels_total``, ``pixels_used`` (landed in a voxel, labeled or not), ``rejected_invalid``
            (NaN/inf), ``rejected_nonpositive`` (<= 0), ``rejected_out_of_range`` (outside
            ``[depth_min, depth_max]``), ``rejected_unlabeled`` (used, but -1 at every scale),
            ``voxels_allocated``, ``splits``, ``votes`` (votes applied, with positive weight) and ``pairs``;
            the memory budget's ``budget_refused_voxels``, ``budget_refused_points`` (pixels of refused voxels,
            not in ``pixels_used``), ``budget_refused_splits``, ``budget_refused_votes`` and ``budget_reached``
            (bool: this call refused some growth).

        Raises:
            TypeError: a wrong dtype. ValueError: a wrong shape, bad ``K``, non-rigid or non-finite ``T_wc``,
            ``label_maps`` ids out of range, non-finite ``mask_features`` or bad ``mask_confidence``, a
            negative ``frame_index``; the map is left unchanged.
        """
    def integrate_semantic_frame(
        self,
        depth: npt.NDArray[np.float32],
        K: npt.NDArray[np.float32],
        T_wc: npt.NDArray[np.float32],
        label_maps: npt.NDArray[np.int32],
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        mask_pixel_offsets: npt.NDArray[np.int64],
        mask_pixels: npt.NDArray[np.int64],
        point_stride: int,
        frame_index: int,
    ) -> tuple[dict[str, Any], npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """:meth:`integrate_frame` and :meth:`observe_instances` of one frame in one call, from one back-projection.

        The voxels are integrated as :meth:`integrate_frame` does. Mask ``j``'s instance candidate has the points
        of its pixels ``mask_pixels[mask_pixel_offsets[j]:mask_pixel_offsets[j + 1]]`` (flat ``v * W + u``) that
        lie on the ``point_stride`` grid (``u % point_stride == 0`` and ``v % point_stride == 0``) and whose depth
        the voxel integration keeps, back-projected bit for bit as the voxels' points, in the order given. With no
        memory budget the map ends exactly as after ``integrate_frame`` then ``observe_instances`` with those
        points (under a budget, instances are observed first). Everything is checked before the map changes.

        Args:
            depth: ``(H, W)`` float32 depth in meters (as :meth:`integrate_frame`).
            K: ``(3, 3)`` float32 intrinsics.
            T_wc: ``(4, 4)`` float32 rigid camera-to-world transform.
            label_maps: ``(S, H, W)`` int32 mask ids per scale, -1 = none.
            mask_features: ``(M, D)`` float32 finite non-zero mask features.
            mask_confidence: ``(M,)`` float32 finite confidences >= 0.
            mask_pixel_offsets: ``(M + 1,)`` int64 CSR offsets, non-decreasing from 0 to P.
            mask_pixels: ``(P,)`` int64 flat pixel indices in ``[0, H * W)``.
            point_stride: Pixel step of the instance points, >= 1.
            frame_index: Frame number >= 0.

        Returns:
            ``(stats, instance_ids (M,) int64, merged (M,) bool)``: the stats of :meth:`integrate_frame` plus
            ``instances_observed``, ``instances_new``, ``instances_merged``, ``budget_refused_instances`` (with
            ``budget_reached`` covering them too); ids are -1 for skipped candidates (fewer than
            ``instance_min_points`` points) and refused ones.

        Raises:
            TypeError: a wrong dtype. ValueError: as :meth:`integrate_frame`, plus bad CSR offsets, a pixel
            index out of range, ``point_stride`` < 1; the map is left unchanged.
        """
    def integrate_points(
        self,
        points: npt.NDArray[np.float32],
        label_maps: npt.NDArray[np.int32],
        mask_features: npt.NDArray[np.float32],
        mask_confidence: npt.NDArray[np.float32],
        frame_index: int,
    ) -> dict[str, int]:
        """Integrate world points ``(N, 3)`` with labels ``(S, N)`` int32; returns the stats dict.

        This is what :meth:`integrate_frame` does after back-projection. Non-finite points count as
        ``rejected_invalid``, points beyond the grid range as ``rejected_out_of_range``.
        """
    def fused_features(
        self, scale: int | None = None
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Fused feature ``normalise(sum_q K_q M_q)`` of every leaf (ascending leaf id).

        Returns:
            ``(leaf_ids (L,), features (L, S, D), observed (L, S))``, or ``(L, D)`` and ``(L,)`` for one
            ``scale``; unobserved rows are zero.
        """
    def queue(
        self, node: int, scale: int
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        """The feature queue of (``node``, ``scale``): ``(features (q, D), weights (q,), last_seen (q,))``.

        Rule: an observation ``f`` (normalised) of weight ``k`` merges into the most similar entry when their
        cosine is >= ``merge_threshold``: ``M <- (K M + k f) / (K + k)``, ``K <- K + k``; else it opens an
        entry, replacing the lowest-``K`` one when the queue is full. ``M`` is the exact weighted mean of the
        unit observations it absorbed (norm <= 1; directions are normalised when read). Empty arrays if never
        observed.

        Raises:
            KeyError: unknown ``node``. ValueError: ``scale`` out of range.
        """

    # ---- relevance (relevance.rs) ----
    def text_scores(
        self, text_features: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Cosines of text features ``(T, D)`` (normalised here) against every leaf's fused features.

        Returns:
            ``(leaf_ids (L,) ascending, cosine (T, L, S), observed (L, S))``; cosine is ``-inf`` where
            unobserved.
        """
    def relevance(
        self, text_features: npt.NDArray[np.float32], negative_features: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        """LERF relevancy ``min_j softmax(10 [cos_pos, cos_neg_j])[0]`` at each leaf's best observed scale.

        Args:
            text_features: ``(T, D)`` float32 query features.
            negative_features: ``(Nn, D)`` float32 canonical negatives ("object", "things", "stuff",
                "texture"), Nn >= 1.

        Returns:
            ``(leaf_ids (L,), relevancy (T, L) in [0, 1], best_scale (T, L))``; 0 and -1 where no scale is
            observed.
        """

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
        (linear interpolation, as ``np.quantile``). Points must lie in the grid range (``|x| / voxel_size <
        1e7`` per axis, the rule by which :meth:`integrate_points` rejects points as out of range).

        Returns:
            ``(instance_ids (M,) int64, -1 for skipped candidates and those the memory budget refused; merged
            (M,) bool)``.

        Raises:
            TypeError: a wrong dtype. ValueError: wrong shapes, bad offsets, non-finite or out-of-grid points,
            zero or non-finite features, bad confidences, a negative ``frame_index``; nothing changes.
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
        self,
        text_features: npt.NDArray[np.float32],
        top_k: int,
        negative_features: npt.NDArray[np.float32] | None = None,
    ) -> tuple[
        npt.NDArray[np.int64],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
    ]:
        """Top ``top_k`` (>= 1) instances per text feature (T, D) by cosine, with their LERF relevancy, in one call.

        Relevancy of a hit: ``min_j softmax(10 [c, c_j])[0]`` with ``c`` its score and ``c_j`` the cosine of its
        feature with canonical negative ``j`` (``negative_features`` (Nn, D), Nn >= 1, normalised here).

        Returns:
            ``(ids (T, K) int64, scores (T, K) float32, centroids (T, K, 3), extent_min (T, K, 3),
            extent_max (T, K, 3), relevancy (T, K) float32)`` with K = top_k, sorted by score descending then id
            ascending; padded with id -1, score -inf, NaN boxes and NaN relevancy when fewer than top_k
            instances exist; relevancy is NaN throughout when ``negative_features`` is None.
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
