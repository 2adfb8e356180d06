"""Plain numpy reference of base-voxel allocation, corner ids and trilinear corner lookup."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: Corner / child offsets, row ``i`` = ``(i & 1, (i >> 1) & 1, (i >> 2) & 1)``.
CORNER_OFFSETS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.int64)

_BIAS = 1 << 20


def encode_keys(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Pack integer keys (N, 3) with |coordinate| < 2**20 into one sortable int64 per key."""
    k = keys.astype(np.int64) + _BIAS
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def first_appearance_unique(codes: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Unique values in order of first appearance and, per input, the index of its value in that order."""
    uniq, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return uniq[order], rank[inverse.reshape(-1)]


class ReferenceGrid:
    """Base voxels allocated from points, with ids in order of first appearance (as the core assigns them).

    Args:
        points: (N, 3) world points used to allocate voxels (non-finite rows are ignored).
        voxel_size: Side of a base voxel in meters.
    """

    def __init__(self, points: npt.NDArray[np.float32], voxel_size: float) -> None:
        self.voxel_size = np.float32(voxel_size)
        p = np.asarray(points, dtype=np.float32)
        p = p[np.isfinite(p).all(axis=1)]
        keys = np.floor(p / self.voxel_size).astype(np.int64)
        codes, _ = first_appearance_unique(encode_keys(keys))
        # decode the unique codes back to keys, in first-appearance order
        self.keys = np.stack(
            [(codes >> 42) - _BIAS, ((codes >> 21) & ((1 << 21) - 1)) - _BIAS, (codes & ((1 << 21) - 1)) - _BIAS],
            axis=1,
        )
        corner_keys = (self.keys[:, None, :] + CORNER_OFFSETS[None]).reshape(-1, 3)
        corner_codes, corner_ids = first_appearance_unique(encode_keys(corner_keys))
        self.corner_ids = corner_ids.reshape(-1, 8)
        self.num_corners = corner_codes.size
        own_codes = encode_keys(self.keys)
        self._sorted_ids = np.argsort(own_codes, kind="stable")
        self._sorted_codes = own_codes[self._sorted_ids]

    def base_of_points(self, points: npt.NDArray[np.float32]) -> npt.NDArray[np.int64]:
        """Base voxel id of each point, -1 where none is allocated."""
        p = np.asarray(points, dtype=np.float32)
        finite = np.isfinite(p).all(axis=1)
        keys = np.floor(np.where(finite[:, None], p, 0) / self.voxel_size).astype(np.int64)
        codes = encode_keys(keys)
        pos = np.searchsorted(self._sorted_codes, codes).clip(0, max(self._sorted_codes.size - 1, 0))
        found = finite & (self._sorted_codes.size > 0)
        if self._sorted_codes.size:
            found &= self._sorted_codes[pos] == codes
        out = np.full(p.shape[0], -1, dtype=np.int64)
        if self._sorted_codes.size:
            out[found] = self._sorted_ids[pos[found]]
        return out

    def corner_lookup(
        self, points: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Corner ids (N, 8), trilinear weights (N, 8) and validity (N,), as ``VoxelMap.corner_lookup``."""
        p = np.asarray(points, dtype=np.float32)
        base = self.base_of_points(p)
        valid = base >= 0
        g = p / self.voxel_size
        f = np.clip(g - np.floor(g), 0.0, 1.0)
        f = np.where(valid[:, None], f, 0.0).astype(np.float32)
        off = CORNER_OFFSETS[None].astype(np.float32)
        w = np.prod(np.where(off == 1, f[:, None, :], 1.0 - f[:, None, :]), axis=2).astype(np.float32)
        ids = (
            np.where(valid[:, None], self.corner_ids[base.clip(0)], -1)
            if self.keys.size
            else np.full((p.shape[0], 8), -1)
        )
        w = np.where(valid[:, None], w, 0.0).astype(np.float32)
        return ids.astype(np.int64), w, valid
