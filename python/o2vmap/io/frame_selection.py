"""Frame selections: the ``A:B:S`` text of ``o2vmap map --frames`` and of a run folder's ``run.dataset.frames``."""

from __future__ import annotations

import re

_SELECTION = re.compile(r"\s*-?\d*\s*(:\s*-?\d*\s*(:\s*\d*\s*)?)?")


def parse_frames(text: str | None) -> slice:
    """``"A:B:S"`` (Python slice syntax, each part optional; ``"A"`` alone means ``A:``) -> slice.

    Args:
        text: The selection; None or blank selects every frame.

    Returns:
        The slice of dataset positions.

    Raises:
        ValueError: Not of that form, or a step < 1 (the message names ``--frames``).

    Example:
        >>> parse_frames("0:100:2")
        slice(0, 100, 2)
        >>> parse_frames("5")
        slice(5, None, None)
    """
    if text is None or text.strip() == "":
        return slice(None)
    if not isinstance(text, str) or not _SELECTION.fullmatch(text):
        raise ValueError(f"--frames: expected A:B:S with integers (e.g. 0:100:2), got {text!r}")
    parts = [p.strip() for p in text.split(":")]
    nums = [int(p) if p else None for p in parts] + [None] * (3 - len(parts))
    if nums[2] is not None and nums[2] < 1:
        raise ValueError(f"--frames: step must be >= 1, got {nums[2]}")
    return slice(nums[0], nums[1], nums[2])
