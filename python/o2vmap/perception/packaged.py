"""Locate model files shipped inside installed registry packages (the offline weights of scripts/offline-models.txt)."""

from __future__ import annotations

import importlib.util
from pathlib import Path


def packaged_path(package: str, relative: str, not_installed: str, missing: str, probe: str | None = None) -> Path:
    """Path ``relative`` inside the installed top-level ``package``.

    Args:
        package: Import name of the package that carries the files.
        relative: Path of the file or folder inside the package.
        not_installed: Error message when the package is not installed.
        missing: Start of the error message when the file is absent (``": <path>"`` is appended).
        probe: For a folder, a file inside it that must exist; None checks ``relative`` itself as a file.

    Returns:
        The absolute path of ``relative``.

    Raises:
        FileNotFoundError: If the package is not installed or the file is missing from it.
    """
    spec = importlib.util.find_spec(package)
    if spec is None or spec.origin is None:
        raise FileNotFoundError(not_installed)
    path = Path(spec.origin).parent / relative
    if not (path / probe if probe is not None else path).is_file():
        raise FileNotFoundError(f"{missing}: {path}")
    return path
