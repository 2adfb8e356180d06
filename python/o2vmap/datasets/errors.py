"""The error raised for malformed dataset folders."""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset folder or file is malformed; the message names the file (and line, where there is one)."""
