"""This process's connection to a Ray cluster, shared by o2vmap's users of Ray and closed by the last of them.

:func:`acquire` connects (``ray.init``) unless the process is connected already; :func:`release` drops one user
and, when the last one is gone and o2vmap made the connection, calls ``ray.shutdown()``: a local cluster that
``ray.init`` started is stopped with it (its raylet, object store, GCS and workers), a joined cluster is only left.
A connection the caller made before (``ray.init`` in their own code, or inside a Ray worker) is never closed here.

Ray is imported only when a connection is asked for (the ``ray`` extra: ``pip install 'o2vmap[ray]'``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

_LOCK = threading.Lock()
_USERS = 0
_OWNED = False
_STARTED_LOCAL = False


@dataclass(frozen=True)
class Connection:
    """What :func:`acquire` found or made."""

    started_local: bool
    """o2vmap started a new local cluster in this process (``ray.init`` without a running cluster to join)."""
    owned: bool
    """o2vmap made the connection (and closes it with the last :func:`release`)."""
    address: str
    """The cluster's address (``host:port`` of its GCS)."""


def import_ray() -> Any:
    """The ``ray`` module.

    Raises:
        ImportError: Ray is not installed (the message names the extra).
    """
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - ray is part of the all extra
        raise ImportError(
            "perception.executor='ray' and --ray need the ray package: pip install 'o2vmap[ray]'"
        ) from exc
    return ray


def acquire(address: str | None) -> Connection:
    """Connect to Ray (once per process) and count one more user of the connection.

    Args:
        address: ``ray.init``'s address: None (``$RAY_ADDRESS``, else a cluster started with ``ray start`` on this
            machine, else a new local cluster), ``"auto"``, ``"local"``, ``"host:port"`` or ``"ray://host:port"``.
            Ignored when the process is connected already.

    Returns:
        The connection.

    Raises:
        ConnectionError: No cluster answers at ``address`` (the message names it).
        ValueError: ``address`` is not an address Ray understands.
    """
    global _USERS, _OWNED, _STARTED_LOCAL
    ray = import_ray()
    with _LOCK:
        if not ray.is_initialized():
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            except ConnectionError as exc:
                raise ConnectionError(f"ray address {address!r}: no Ray cluster answers ({exc})") from exc
            except ValueError as exc:
                raise ValueError(f"ray address {address!r}: {exc}") from exc
            _OWNED = True
            node = getattr(getattr(ray, "_private", None), "worker", None)
            node = getattr(node, "_global_node", None)
            _STARTED_LOCAL = bool(getattr(node, "head", False))
        _USERS += 1
        return Connection(started_local=_OWNED and _STARTED_LOCAL, owned=_OWNED, address=_gcs_address(ray))


def release() -> bool:
    """Drop one user; the last one closes a connection o2vmap made (``ray.shutdown()``).

    Returns:
        Whether the connection was closed now.
    """
    global _USERS, _OWNED, _STARTED_LOCAL
    with _LOCK:
        if _USERS == 0:
            return False
        _USERS -= 1
        if _USERS > 0 or not _OWNED:
            return False
        _OWNED = _STARTED_LOCAL = False
        import ray

        if ray.is_initialized():
            ray.shutdown()
        return True


def users() -> int:
    """Users of the connection now (for tests and diagnostics)."""
    with _LOCK:
        return _USERS


def _gcs_address(ray: Any) -> str:
    try:
        return str(ray.get_runtime_context().gcs_address)
    except Exception:  # an older or client-mode runtime context without it
        return "?"
