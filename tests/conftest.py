"""Shared pytest fixtures: the real-data folder and deterministic seeds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def data_root() -> Path:
    """The shared RGB-D data folder: ``$O2V_DATA`` or ``../shared/data`` next to the checkout."""
    return Path(os.environ.get("O2V_DATA", str(_DEFAULT_DATA))).resolve()


@pytest.fixture
def shared_data() -> Path:
    """The shared data folder, or skip the test with the reason when it is absent."""
    root = data_root()
    if not root.is_dir():
        pytest.skip(f"shared RGB-D data not found at {root} (set O2V_DATA)")
    return root
