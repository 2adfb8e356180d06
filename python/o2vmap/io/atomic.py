"""Atomic file writes: a temporary file in the destination's folder, flushed and fsynced, then ``os.replace``."""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

_TEMPORARY = re.compile(r"\.(?P<target>.+)\.[A-Za-z0-9_]+\.tmp")
"""Names of the temporary files :func:`atomic_write_bytes` makes: ``.NAME.XXXXXXXX.tmp`` beside ``NAME``."""


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one.

    The bytes go to a temporary file ``.NAME.XXXXXXXX.tmp`` in the same folder (flushed and fsynced), which then
    replaces ``path``. A failed write removes its temporary file; a killed process leaves it behind
    (:func:`temporary_files` finds such leftovers).

    Args:
        path: Destination file (its folder is created).
        data: The bytes.

    Returns:
        The destination path.

    Raises:
        OSError: The file cannot be written (disk full, file too large, no permission, ...); the message names
            ``path`` and the old file, if any, is unchanged.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _naming(exc, path) from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _naming(exc, path) from exc
        raise
    return path


def temporary_files(folder: str | os.PathLike[str]) -> list[tuple[Path, str]]:
    """The temporary files of atomic writes in ``folder`` that were never replaced (e.g. the writer was killed).

    Args:
        folder: A folder (missing: none).

    Returns:
        ``(temporary file, the name it was to replace)`` pairs, sorted by name.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    found = []
    for path in sorted(root.glob(".*.tmp")):
        match = _TEMPORARY.fullmatch(path.name)
        if match and path.is_file():
            found.append((path, match.group("target")))
    return found


def _naming(exc: OSError, path: Path) -> OSError:
    """An OSError of the same kind (errno) whose message names the destination file."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno is None:
        return OSError(f"cannot write {path}: {reason}")
    return OSError(exc.errno, f"cannot write {path}: {reason}")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Atomically write UTF-8 text (see :func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], value: Any) -> Path:
    """Atomically write ``value`` as indented JSON (see :func:`atomic_write_bytes`)."""
    return atomic_write_text(path, json.dumps(value, indent=2, sort_keys=False) + "\n")


def torch_bytes(obj: Any) -> bytes:
    """``torch.save`` of ``obj`` into bytes (tensors, dicts, lists, numbers and strings)."""
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's contents."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
