"""Numpy reference of frame integration: back-projection, allocation, grouping, adaptive splitting and voting.

It mirrors ``VoxelMap.integrate_frame`` / ``VoxelMap.integrate_points`` of the Rust core (``fusion.rs``,
``features.rs``) step by step, vectorised: ``np.unique`` over ``(leaf, scale, mask)`` codes replaces the
per-leaf sorts, ``searchsorted`` over packed voxel keys replaces the hash map, and the sequential per-queue
votes are applied one *rank* at a time (the r-th vote of every queue at once), so the only Python loops run
over split levels, vote ranks and within-voxel mask offsets, never over pixels or voxels.

Arithmetic follows the core's f32 operation order (back-projection ``(u - cx) / fx * z``, then ``R p + t``
left to right, keys ``floor(p / voxel_size)``), so allocated keys agree exactly. Queue rows are kept in
float32: compare with a map built with ``feature_precision="f32"``. Packed voxel keys use 21 bits per axis
(|key| < 2^20 voxels).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from o2vmap.reference.corners import encode_keys

MASK_BITS = 28
MAX_GRID_COORD = 1.0e7


def backproject(
    depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, depth_min: float, depth_max: float
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Back-project the valid pixels of a depth image (OpenCV camera, pixel centers at integer ``(u, v)``).

    Args:
        depth: ``(H, W)`` float32 depth in meters.
        K: ``(3, 3)`` intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        T_wc: ``(4, 4)`` camera-to-world transform.
        depth_min: Depths below this are rejected as out of range.
        depth_max: Depths above this are rejected as out of range.

    Returns:
        ``(points (N, 3) float32 world points, pixel (N,) int64 flat pixel index v * W + u, counts)`` where
        ``counts`` has ``rejected_invalid`` (NaN/inf), ``rejected_nonpositive`` (<= 0) and
        ``rejected_out_of_range``.
    """
    h, w = depth.shape
    z = depth.astype(np.float32).ravel()
    finite = np.isfinite(z)
    zf = np.where(finite, z, np.float32(0.0))
    positive = finite & (zf > 0)
    in_range = positive & (zf >= np.float32(depth_min)) & (zf <= np.float32(depth_max))
    counts = {
        "rejected_invalid": int((~finite).sum()),
        "rejected_nonpositive": int((finite & ~positive).sum()),
        "rejected_out_of_range": int((positive & ~in_range).sum()),
    }
    pixel = np.flatnonzero(in_range)
    zv = z[pixel]
    k = K.astype(np.float32)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    u = (pixel % w).astype(np.float32)
    v = (pixel // w).astype(np.float32)
    x = (u - cx) / fx * zv
    y = (v - cy) / fy * zv
    t = T_wc.astype(np.float32)
    pts = np.empty((len(pixel), 3), np.float32)
    for r in range(3):
        pts[:, r] = t[r, 0] * x + t[r, 1] * y + t[r, 2] * zv + t[r, 3]
    return pts, pixel.astype(np.int64), counts


def mask_points(
    masks: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    T_wc: np.ndarray,
    stride: int,
    voxel_size: float,
    depth_min: float,
    depth_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The instance points of ``VoxelMap.integrate_semantic_frame``, bit for bit, in CSR form.

    Each mask's pixels on the ``stride`` grid (row-major) whose depth the voxel integration keeps (the pixels of
    :func:`backproject` whose point lies in the grid range), with the points of :func:`backproject` (the core's f32
    arithmetic).

    Args:
        masks: bool ``(M, H, W)``.
        depth: ``(H, W)`` float32 depth in meters.
        K: ``(3, 3)`` intrinsics.
        T_wc: ``(4, 4)`` camera-to-world.
        stride: Pixel step, >= 1.
        voxel_size: Base voxel side (for the grid range).
        depth_min: Nearest depth kept.
        depth_max: Farthest depth kept.

    Returns:
        ``(offsets (M + 1,) int64, points (N, 3) float32)``.
    """
    pts, pixel, _ = backproject(depth, K, T_wc, depth_min, depth_max)
    in_grid = np.abs(np.floor(pts / np.float32(voxel_size))).max(axis=1, initial=0) < MAX_GRID_COORD
    row_of_pixel = np.full(depth.size, -1, np.int64)
    row_of_pixel[pixel[in_grid]] = np.flatnonzero(in_grid)
    on_grid = np.zeros(depth.shape, bool)
    on_grid[::stride, ::stride] = True
    owner, v, u = np.nonzero(np.asarray(masks, bool) & on_grid[None])
    rows = row_of_pixel[v * depth.shape[1] + u]
    keep = rows >= 0
    offsets = np.zeros(masks.shape[0] + 1, np.int64)
    np.cumsum(np.bincount(owner[keep], minlength=masks.shape[0]), out=offsets[1:])
    return offsets, np.ascontiguousarray(pts[rows[keep]])


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` scaled to unit length (float32)."""
    x = x.astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@dataclass
class ReferenceMap:
    """A plain-array model of the core map's octree and feature queues (float32 rows)."""

    voxel_size: float = 0.16
    max_depth: int = 1
    feature_dim: int = 512
    num_scales: int = 3
    queue_capacity: int = 4
    merge_threshold: float = 0.85
    split_threshold: float = 0.75
    split_min_pixels: int = 4
    depth_min: float = 0.05
    depth_max: float = 12.0
    base_keys: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))
    base_root: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    node_depth: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    node_coord: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    node_first_child: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    slot: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rows: np.ndarray | None = None
    weights: np.ndarray | None = None
    last_seen: np.ndarray | None = None
    lens: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        """Allocate the empty queue arrays."""
        q, d = self.queue_capacity, self.feature_dim
        self.rows = np.zeros((0, q, d), np.float32)
        self.weights = np.zeros((0, q), np.float32)
        self.last_seen = np.zeros((0, q), np.int64)

    # ---- octree ----
    def _allocate(self, keys: np.ndarray) -> np.ndarray:
        """Allocate keys (N, 3) in order of first appearance; returns the base id of each."""
        codes = encode_keys(keys)
        old = encode_keys(self.base_keys)
        found = np.zeros(len(codes), bool)
        if len(old):
            so = np.sort(old)
            pos = np.minimum(np.searchsorted(so, codes), len(so) - 1)
            found = so[pos] == codes
        _, first = np.unique(codes[~found], return_index=True)
        new_keys = keys[~found][np.sort(first)]
        n_new = len(new_keys)
        if n_new:
            n0 = len(self.node_depth)
            self.base_keys = np.concatenate([self.base_keys, new_keys.astype(np.int32)])
            self.base_root = np.concatenate([self.base_root, n0 + np.arange(n_new)])
            self._add_nodes(np.zeros(n_new, np.int64), new_keys.astype(np.int64))
        allc = encode_keys(self.base_keys)
        order = np.argsort(allc, kind="stable")
        return order[np.searchsorted(allc[order], codes)]

    def _add_nodes(self, depth: np.ndarray, coord: np.ndarray) -> None:
        self.node_depth = np.concatenate([self.node_depth, depth])
        self.node_coord = np.concatenate([self.node_coord, coord])
        self.node_first_child = np.concatenate([self.node_first_child, np.full(len(depth), -1, np.int64)])
        self.slot = np.concatenate([self.slot, np.full(len(depth) * self.num_scales, -1, np.int64)])

    def leaf_of(self, points: np.ndarray, base: np.ndarray) -> np.ndarray:
        """The leaf node holding each point of its base voxel (descends one level per iteration)."""
        node = self.base_root[base]
        vs = np.float32(self.voxel_size)
        for _ in range(self.max_depth):
            inner = self.node_first_child[node] >= 0
            if not inner.any():
                break
            n = node[inner]
            child = vs / (2.0 ** (self.node_depth[n] + 1)).astype(np.float32)
            g = np.floor(points[inner] / child[:, None]).astype(np.int64)
            rel = np.clip(g - self.node_coord[n] * 2, 0, 1)
            node = node.copy()
            node[inner] = self.node_first_child[n] + (rel[:, 0] | (rel[:, 1] << 1) | (rel[:, 2] << 2))
        return node

    def leaf_ids(self) -> np.ndarray:
        """Ids of all current leaves, ascending."""
        return np.flatnonzero(self.node_first_child < 0)

    def _split(self, leaves: np.ndarray) -> None:
        """Split ``leaves`` (ascending) into 8 children each; children copy the parent's queues."""
        first = len(self.node_depth) + 8 * np.arange(len(leaves))
        self.node_first_child[leaves] = first
        offs = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.int64)
        coord = (self.node_coord[leaves][:, None, :] * 2 + offs[None]).reshape(-1, 3)
        self._add_nodes(np.repeat(self.node_depth[leaves] + 1, 8), coord)
        s = self.num_scales
        children = (first[:, None] + np.arange(8)[None]).ravel()
        parents = np.repeat(leaves, 8)
        for sc in range(s):
            src = self.slot[parents * s + sc]
            has = src >= 0
            self._copy_blocks(src[has], children[has] * s + sc)

    # ---- queues ----
    def _new_blocks(self, n: int) -> np.ndarray:
        q, d = self.queue_capacity, self.feature_dim
        b0 = len(self.lens)
        self.rows = np.concatenate([self.rows, np.zeros((n, q, d), np.float32)])
        self.weights = np.concatenate([self.weights, np.zeros((n, q), np.float32)])
        self.last_seen = np.concatenate([self.last_seen, np.zeros((n, q), np.int64)])
        self.lens = np.concatenate([self.lens, np.zeros(n, np.int64)])
        return b0 + np.arange(n)

    def _copy_blocks(self, src: np.ndarray, dst_slots: np.ndarray) -> None:
        dst = self._new_blocks(len(src))
        self.slot[dst_slots] = dst
        self.rows[dst] = self.rows[src]
        self.weights[dst] = self.weights[src]
        self.last_seen[dst] = self.last_seen[src]
        self.lens[dst] = self.lens[src]

    def vote(self, slots: np.ndarray, feats: np.ndarray, k: np.ndarray, frame: int) -> None:
        """Apply votes (slots ``node * S + scale``, unit feature rows, weights), in order per queue."""
        keep = k > 0
        slots, feats, k = slots[keep], feats[keep], k[keep]
        if len(slots) == 0:
            return
        missing = np.unique(slots[self.slot[slots] < 0])
        self.slot[missing] = self._new_blocks(len(missing))
        block = self.slot[slots]
        order = np.argsort(block, kind="stable")
        sb = block[order]
        starts = np.r_[0, np.flatnonzero(np.diff(sb)) + 1]
        rank = np.empty(len(sb), np.int64)
        rank[order] = np.arange(len(sb)) - np.repeat(starts, np.diff(np.r_[starts, len(sb)]))
        q = self.queue_capacity
        thr = np.float32(self.merge_threshold)
        for r in range(int(rank.max()) + 1):
            sel = rank == r
            b, f, kk = block[sel], feats[sel], k[sel].astype(np.float32)
            rows, n = self.rows[b], self.lens[b]
            used = np.arange(q)[None] < n[:, None]
            norm = np.sqrt(np.einsum("bqd,bqd->bq", rows, rows))
            cos = np.einsum("bqd,bd->bq", rows, f) / np.where(norm > 0, norm, 1)
            cos = np.where(norm > 0, cos, np.float32(-1.0))
            cos = np.where(used, cos, -np.inf)
            best = np.argmax(cos, axis=1)
            merge = (n > 0) & (cos[np.arange(len(b)), best] >= thr)
            mb, me = b[merge], best[merge]
            kold = self.weights[mb, me]
            total = kold + kk[merge]
            a, c = kold / total, kk[merge] / total
            self.rows[mb, me] = a[:, None] * self.rows[mb, me] + c[:, None] * f[merge]
            self.weights[mb, me] = total
            self.last_seen[mb, me] = frame
            ob, on = b[~merge], n[~merge]
            oe = np.where(on < q, on, np.argmin(self.weights[ob], axis=1))
            self.rows[ob, oe] = f[~merge]
            self.weights[ob, oe] = kk[~merge]
            self.last_seen[ob, oe] = frame
            self.lens[ob] = np.minimum(on + 1, q)

    def fused_features(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(leaf_ids (L,), features (L, S, D), observed (L, S))`` like ``VoxelMap.fused_features``."""
        leaves = self.leaf_ids()
        s, d = self.num_scales, self.feature_dim
        slots = (leaves[:, None] * s + np.arange(s)[None]).ravel()
        blk = self.slot[slots]
        out = np.zeros((len(slots), d), np.float32)
        has = blk >= 0
        if has.any():
            b = blk[has]
            used = np.arange(self.queue_capacity)[None] < self.lens[b][:, None]
            w = np.where(used, self.weights[b], 0)
            v = np.einsum("bq,bqd->bd", w, self.rows[b])
            nrm = np.linalg.norm(v, axis=1)
            ok = nrm > 0
            v[ok] /= nrm[ok, None]
            v[~ok] = 0
            out[has] = v
            has[np.flatnonzero(has)[~ok]] = False
        return leaves, out.reshape(len(leaves), s, d), has.reshape(len(leaves), s)

    # ---- integration ----
    def integrate_points(
        self,
        points: np.ndarray,
        label_maps: np.ndarray,
        mask_features: np.ndarray,
        mask_confidence: np.ndarray,
        frame_index: int,
        columns: np.ndarray | None = None,
    ) -> dict[str, int]:
        """Integrate world points with labels ``(S, C)``; ``columns[i]`` is point i's label column.

        ``columns`` defaults to ``arange(N)`` (labels ``(S, N)``, as ``VoxelMap.integrate_points``).

        Returns:
            The stats dict of ``VoxelMap.integrate_points``.
        """
        pts = points.astype(np.float32)
        cols = np.arange(len(pts)) if columns is None else columns
        stats = dict.fromkeys(
            [
                "pixels_total",
                "pixels_used",
                "rejected_invalid",
                "rejected_nonpositive",
                "rejected_out_of_range",
                "rejected_unlabeled",
                "voxels_allocated",
                "splits",
                "votes",
                "pairs",
                "budget_refused_voxels",
                "budget_refused_points",
                "budget_refused_splits",
                "budget_refused_votes",
            ],
            0,
        )
        stats["budget_reached"] = False  # the reference has no memory budget (an unbounded map never refuses)
        stats["pixels_total"] = len(pts)
        finite = np.isfinite(pts).all(axis=1)
        stats["rejected_invalid"] = int((~finite).sum())
        pts, cols = pts[finite], cols[finite]
        g = np.floor(pts / np.float32(self.voxel_size))
        ok = np.abs(g).max(axis=1, initial=0) < MAX_GRID_COORD
        stats["rejected_out_of_range"] = int((~ok).sum())
        pts, cols, keys = pts[ok], cols[ok], g[ok].astype(np.int64)
        nb = len(self.base_keys)
        base = self._allocate(keys)
        stats["voxels_allocated"] = len(self.base_keys) - nb
        stats["pixels_used"] = len(pts)
        labels = label_maps[:, cols].astype(np.int64)  # (S, N)
        stats["rejected_unlabeled"] = int((labels < 0).all(axis=0).sum())
        unit = unit_rows(mask_features)
        gram = unit @ unit.T
        s_count = self.num_scales
        active = np.arange(len(pts))
        done = []
        while True:
            leaf = self.leaf_of(pts[active], base[active])
            sc = np.repeat(np.arange(s_count), len(active))
            lab = labels[:, active].ravel()
            lf = np.tile(leaf, s_count)
            m = lab >= 0
            codes = (lf[m] << 32) | (sc[m] << MASK_BITS) | lab[m]
            ucodes, counts = np.unique(codes, return_counts=True)
            uleaf = ucodes >> 32
            # split test: two strong masks of one (leaf, scale) with cosine < split_threshold
            strong = counts >= self.split_min_pixels
            sc_codes = ucodes[strong] >> MASK_BITS
            smask = ucodes[strong] & ((1 << MASK_BITS) - 1)
            flag = np.zeros(len(sc_codes), bool)
            for o in range(1, len(sc_codes)):
                same = sc_codes[:-o] == sc_codes[o:]
                if not same.any():
                    break
                low = same & (gram[smask[:-o], smask[o:]] < np.float32(self.split_threshold))
                flag[:-o] |= low
            split = np.unique(sc_codes[flag] >> (32 - MASK_BITS))
            split = split[self.node_depth[split] < self.max_depth]
            keep = ~np.isin(uleaf, split)
            done.append((ucodes[keep], counts[keep]))
            if len(split) == 0:
                break
            self._split(split)
            stats["splits"] += len(split)
            active = active[np.isin(leaf, split)]
        codes = np.concatenate([c for c, _ in done])
        counts = np.concatenate([n for _, n in done])
        order = np.argsort(codes, kind="stable")
        codes, counts = codes[order], counts[order]
        mask = codes & ((1 << MASK_BITS) - 1)
        k = counts.astype(np.float32) * mask_confidence.astype(np.float32)[mask]
        stats["pairs"] = len(codes)
        stats["votes"] = int((k > 0).sum())
        slots = (codes >> 32) * s_count + ((codes >> MASK_BITS) & 0xF)
        self.vote(slots, unit[mask], k, frame_index)
        return stats

    def integrate_frame(
        self,
        depth: np.ndarray,
        K: np.ndarray,
        T_wc: np.ndarray,
        label_maps: np.ndarray,
        mask_features: np.ndarray,
        mask_confidence: np.ndarray,
        frame_index: int,
    ) -> dict[str, int]:
        """Back-project and integrate one frame, like ``VoxelMap.integrate_frame``.

        ``label_maps`` is ``(S, H, W)``; the other arguments are those of :meth:`integrate_points`.

        Returns:
            The stats dict.
        """
        pts, pixel, counts = backproject(depth, K, T_wc, self.depth_min, self.depth_max)
        flat = label_maps.reshape(label_maps.shape[0], -1)
        stats = self.integrate_points(pts, flat, mask_features, mask_confidence, frame_index, columns=pixel)
        stats["pixels_total"] = depth.size
        for key, val in counts.items():
            stats[key] += val
        return stats
