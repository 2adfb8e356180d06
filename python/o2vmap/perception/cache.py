"""The o2vmap on-disk cache folder for derived artefacts (exported graphs, class-name embeddings)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(sub: str) -> Path:
    """``$O2VMAP_CACHE/<sub>`` or ``~/.cache/o2vmap/<sub>`` (not created here)."""
    return Path(os.environ.get("O2VMAP_CACHE", Path.home() / ".cache" / "o2vmap")) / sub
