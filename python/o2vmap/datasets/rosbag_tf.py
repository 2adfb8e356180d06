"""A TF buffer: the transform tree of ``/tf`` + ``/tf_static`` (or a pose topic), looked up at many stamps at once.

Each edge is ``parent -> child``: a transform ``T_parent_child`` that maps child-frame coordinates into the parent
frame (``p_parent = R p_child + t``), as ``geometry_msgs/TransformStamped`` does. A static edge holds for all times; a
dynamic edge is known between its first and last sample and interpolated in between: translation linearly,
rotation by spherical linear interpolation (slerp) of the unit quaternions. A stamp outside an edge's sample range
has no transform (the lookup says so; it never holds the last value), and ``max_gap`` optionally refuses
interpolation across a gap between samples longer than that.

Lookups are vectorised over stamps (a loop over the few edges of a chain, never over stamps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2vmap.datasets.errors import DatasetError


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` of quaternions ``(N, 4)`` in ``x y z w`` order (normalised here).

    Example:
        >>> quaternion_matrices(np.array([[0.0, 0.0, 0.0, 1.0]]))[0].tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    q = np.asarray(q, np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    m = np.empty((q.shape[0], 3, 3))
    m[:, 0, 0] = 1 - 2 * (y * y + z * z)
    m[:, 0, 1] = 2 * (x * y - z * w)
    m[:, 0, 2] = 2 * (x * z + y * w)
    m[:, 1, 0] = 2 * (x * y + z * w)
    m[:, 1, 1] = 1 - 2 * (x * x + z * z)
    m[:, 1, 2] = 2 * (y * z - x * w)
    m[:, 2, 0] = 2 * (x * z - y * w)
    m[:, 2, 1] = 2 * (y * z + x * w)
    m[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, row by row.

    Args:
        q0: ``(N, 4)`` start quaternions.
        q1: ``(N, 4)`` end quaternions (flipped where needed to take the shorter arc).
        alpha: ``(N,)`` fractions in [0, 1].

    Returns:
        ``(N, 4)`` unit quaternions.

    Example:
        >>> q = slerp(np.array([[0, 0, 0, 1.0]]), np.array([[0, 0, 1.0, 0]]), np.array([0.5]))
        >>> np.round(q, 6).tolist()
        [[0.0, 0.0, 0.707107, 0.707107]]
    """
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    a = np.asarray(alpha, np.float64)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _matrices(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    m = np.zeros((t.shape[0], 4, 4))
    m[:, :3, :3] = quaternion_matrices(q)
    m[:, :3, 3] = t
    m[:, 3, 3] = 1.0
    return m


@dataclass
class Edge:
    """One edge of the tree: ``T_parent_child`` over time (or static)."""

    parent: str
    child: str
    stamps: np.ndarray
    """int64 ``(S,)`` nanoseconds, increasing (one entry for a static edge)."""
    translations: np.ndarray
    """float64 ``(S, 3)``."""
    quaternions: np.ndarray
    """float64 ``(S, 4)`` unit quaternions ``x y z w``."""
    static: bool
    source: str
    """Where the edge came from (``/tf``, ``/tf_static``, a pose topic), for messages."""

    def at(self, stamps: np.ndarray, max_gap: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(T (N, 4, 4), valid (N,))`` at the given stamps (ns)."""
        n = stamps.shape[0]
        if self.static:
            return np.broadcast_to(_matrices(self.translations[:1], self.quaternions[:1]), (n, 4, 4)), np.ones(n, bool)
        times = self.stamps
        valid = (stamps >= times[0]) & (stamps <= times[-1])
        hi = np.clip(np.searchsorted(times, stamps, side="left"), 0, times.size - 1)
        exact = times[hi] == stamps
        lo = np.where(exact, hi, np.maximum(hi - 1, 0))
        span = (times[hi] - times[lo]).astype(np.float64)
        alpha = np.where(span > 0, (stamps - times[lo]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
        alpha = np.clip(alpha, 0.0, 1.0)
        if max_gap is not None:
            valid &= exact | (times[hi] - times[lo] <= max_gap)
        t = self.translations[lo] * (1.0 - alpha[:, None]) + self.translations[hi] * alpha[:, None]
        q = slerp(self.quaternions[lo], self.quaternions[hi], alpha)
        return _matrices(t, q), valid

    def describe(self) -> str:
        """E.g. ``map -> base_link (/tf, 120 samples, 0.000-3.967 s)``."""
        if self.static:
            return f"{self.parent} -> {self.child} ({self.source}, static)"
        return (
            f"{self.parent} -> {self.child} ({self.source}, {self.stamps.size} samples,"
            f" {self.stamps[0] / 1e9:.3f}-{self.stamps[-1] / 1e9:.3f} s)"
        )


@dataclass
class Lookup:
    """The answer of :meth:`TransformBuffer.lookup`."""

    matrices: np.ndarray
    """float64 ``(N, 4, 4)`` ``T_target_source`` (meaningless where not ``valid``)."""
    valid: np.ndarray
    """bool ``(N,)``: every edge of the chain was known at that stamp."""
    reasons: list[str]
    """Per stamp: why it is not valid ('' where valid)."""
    chain: list[Edge]
    """The edges used, from the target's side to the source's."""


class TransformBuffer:
    """The frames and edges of a bag's TF (plus, optionally, a pose topic inserted as an edge)."""

    def __init__(self) -> None:
        """An empty buffer."""
        self._samples: dict[tuple[str, str, bool, str], list[tuple[int, np.ndarray, np.ndarray]]] = {}
        self._edges: dict[str, Edge] | None = None
        self.notes: list[str] = []

    def add(self, parent: str, child: str, stamp: int, t: np.ndarray, q: np.ndarray, static: bool, source: str) -> None:
        """Add one sample of ``T_parent_child`` (ns stamp; ``q`` is ``x y z w``)."""
        if not parent or not child or parent == child:
            return
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-9):
            self.notes.append(f"{source}: ignored a non-finite or zero-quaternion transform {parent} -> {child}")
            return
        self._samples.setdefault((parent, child, static, source), []).append((int(stamp), t, q))
        self._edges = None

    def replace_child(self, child: str, edge: Edge) -> None:
        """Make ``edge`` the only edge into ``child`` (a pose topic overriding the TF's own edge of that frame)."""
        edges = dict(self.edges)
        old = edges.get(child)
        if old is not None:
            self.notes.append(f"{edge.source} replaces the TF edge {old.describe()}")
        edges[child] = edge
        self._edges = edges

    @property
    def edges(self) -> dict[str, Edge]:
        """Child frame -> its edge (a dynamic edge wins over a static one of the same child)."""
        if self._edges is None:
            edges: dict[str, Edge] = {}
            for (parent, child, static, source), samples in self._samples.items():
                edge = make_edge(parent, child, samples, static, source)
                old = edges.get(child)
                if old is not None and (old.parent != parent or old.static != static):
                    keep = old if (not old.static and static) else edge
                    drop = edge if keep is old else old
                    self.notes.append(f"frame {child} has two parents; using {keep.describe()}, not {drop.describe()}")
                    edge = keep
                edges[child] = edge
            self._edges = edges
        return self._edges

    def frames(self) -> list[str]:
        """Every frame named by an edge, sorted."""
        names = set(self.edges)
        names.update(e.parent for e in self.edges.values())
        return sorted(names)

    def path_to_root(self, frame: str) -> list[Edge]:
        """The edges from ``frame`` up to its tree's root (empty for a root or an unknown frame)."""
        path: list[Edge] = []
        seen = {frame}
        current = frame
        while current in self.edges:
            edge = self.edges[current]
            path.append(edge)
            current = edge.parent
            if current in seen:
                raise DatasetError(f"the TF tree has a cycle through frame {current!r}")
            seen.add(current)
        return path

    def root_of(self, frame: str) -> str:
        """The root of ``frame``'s tree (``frame`` itself when it has no parent)."""
        path = self.path_to_root(frame)
        return path[-1].parent if path else frame

    def knows(self, frame: str) -> bool:
        """Whether ``frame`` appears in any edge."""
        return frame in self.edges or any(e.parent == frame for e in self.edges.values())

    def _branches(self, target: str, source: str) -> tuple[list[Edge], list[Edge]] | None:
        """The edges from ``target`` and from ``source`` up to their lowest common ancestor (None: not linked)."""
        up_source = self.path_to_root(source)
        up_target = self.path_to_root(target)
        ancestors_source = [source] + [e.parent for e in up_source]
        ancestors_target = [target] + [e.parent for e in up_target]
        in_target = set(ancestors_target)
        common = next((f for f in ancestors_source if f in in_target), None)
        if common is None:
            return None
        return up_target[: ancestors_target.index(common)], up_source[: ancestors_source.index(common)]

    def chain(self, target: str, source: str) -> list[Edge] | None:
        """The edges linking ``source`` to ``target`` (None when they are in different trees)."""
        branches = self._branches(target, source)
        return None if branches is None else branches[0] + branches[1]

    def lookup(self, target: str, source: str, stamps: np.ndarray, max_gap: float | None = None) -> Lookup:
        """``T_target_source`` at each stamp (ns): maps ``source``-frame points into ``target``.

        Args:
            target: Target frame (e.g. the world).
            source: Source frame (e.g. the camera).
            stamps: int64 ``(N,)`` nanoseconds.
            max_gap: Seconds; refuse to interpolate a dynamic edge across a longer gap between samples (None: no
                limit).

        Returns:
            The transforms, where they are valid, and why the others are not.

        Raises:
            DatasetError: ``target`` and ``source`` are not connected.
        """
        stamps = np.asarray(stamps, np.int64).reshape(-1)
        n = stamps.shape[0]
        branches = self._branches(target, source)
        if branches is None:
            raise DatasetError(
                f"no TF chain links {source!r} to {target!r} (their roots are {self.root_of(source)!r} and"
                f" {self.root_of(target)!r})"
            )
        gap = None if max_gap is None else int(round(max_gap * 1e9))
        valid = np.ones(n, bool)
        reasons = [""] * n

        def along(path: list[Edge]) -> np.ndarray:
            total = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
            for edge in reversed(path):  # T_common_frame = T_common_a @ ... @ T_parent_frame
                m, ok = edge.at(stamps, gap)
                total = total @ m
                for i in np.flatnonzero(valid & ~ok):  # only the frames without a pose get a reason
                    reasons[i] = _why(edge, int(stamps[i]), gap)
                valid[:] &= ok
            return total

        to_target, to_source = branches
        matrices = rigid_inverse(along(to_target)) @ along(to_source)
        return Lookup(matrices, valid, reasons, to_target + to_source)

    def describe(self) -> str:
        """One line per edge."""
        return "; ".join(e.describe() for e in sorted(self.edges.values(), key=lambda e: (e.parent, e.child)))


def make_edge(
    parent: str, child: str, samples: list[tuple[int, np.ndarray, np.ndarray]], static: bool, source: str
) -> Edge:
    """An :class:`Edge` from samples in any order.

    For equal stamps the last sample wins; a static edge keeps its last sample.
    """
    stamps = np.array([s for s, _, _ in samples], np.int64)
    t = np.array([x for _, x, _ in samples], np.float64).reshape(-1, 3)
    q = np.array([x for _, _, x in samples], np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    if static:
        return Edge(parent, child, stamps[-1:], t[-1:], q[-1:], True, source)
    order = np.argsort(stamps, kind="stable")
    stamps, t, q = stamps[order], t[order], q[order]
    last = np.r_[stamps[1:] != stamps[:-1], True]  # the last of each run of equal stamps
    return Edge(parent, child, stamps[last], t[last], q[last], False, source)


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverses of rigid transforms ``(N, 4, 4)`` (``R^T``, ``-R^T t``)."""
    out = np.zeros_like(m)
    rt = np.transpose(m[:, :3, :3], (0, 2, 1))
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rt, m[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _why(edge: Edge, stamp: int, gap: int | None) -> str:
    first, last = int(edge.stamps[0]), int(edge.stamps[-1])
    if stamp < first or stamp > last:
        return (
            f"stamp {stamp / 1e9:.6f} s is outside the buffer's range {first / 1e9:.6f}-{last / 1e9:.6f} s of"
            f" {edge.parent} -> {edge.child} ({edge.source})"
        )
    return f"no sample of {edge.parent} -> {edge.child} ({edge.source}) within {gap / 1e9 if gap else 0:g} s"
