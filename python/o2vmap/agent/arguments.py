"""Checks of agent tool arguments: each returns the clean value or raises :class:`ToolArgumentError` naming it."""

from __future__ import annotations

import math

MAX_TOP_K = 100
"""Largest ``top_k`` a query tool accepts."""
MIN_SIDE = 8
"""Smallest rendered image side, pixels."""
MAX_SIDE = 1024
"""Largest rendered image side, pixels."""
MAX_PIXELS = 640 * 480
"""Largest rendered image area, pixels. Rendering grows with the pixel count: a 640x480 color view of the 8-frame
test map (2319 leaves) took 12 s on one CPU thread (320x240: 3.4 s; measured once on a 2-core CI-like machine)."""


class ToolArgumentError(ValueError):
    """A tool argument is missing, of the wrong type or out of range; the message starts with its name."""


def check_text(value: object, name: str) -> str:
    """A non-empty query text, stripped.

    Args:
        value: The argument.
        name: Its name, for the error message.

    Returns:
        The text without surrounding whitespace.

    Raises:
        ToolArgumentError: Not a string, or empty.
    """
    if not isinstance(value, str):
        raise ToolArgumentError(f"{name}: expected a text, got {type(value).__name__}")
    text = value.strip()
    if not text:
        raise ToolArgumentError(f"{name}: expected a non-empty text")
    return text


def check_int(value: object, name: str, low: int, high: int | None = None) -> int:
    """An integer in ``[low, high]`` (booleans and fractional numbers are refused).

    Args:
        value: The argument.
        name: Its name, for the error message.
        low: Smallest accepted value.
        high: Largest accepted value (None: no bound).

    Returns:
        The integer.

    Raises:
        ToolArgumentError: Not an integer, or out of range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ToolArgumentError(f"{name}: expected an integer, got {type(value).__name__}")
    if isinstance(value, float) and (not math.isfinite(value) or not value.is_integer()):
        raise ToolArgumentError(f"{name}: expected an integer, got {value}")
    number = int(value)
    if number < low or (high is not None and number > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ToolArgumentError(f"{name}: expected an integer {bound}, got {number}")
    return number


def check_size(width: object, height: object, default: tuple[int, int]) -> tuple[int, int]:
    """The ``(width, height)`` of a rendered view.

    Missing sides follow the default's aspect ratio: neither given -> the default (scaled down to fit
    :data:`MAX_PIXELS`); one given -> the other from the default's aspect ratio.

    Args:
        width: Requested width in pixels, or None.
        height: Requested height in pixels, or None.
        default: ``(width, height)`` of the run's camera.

    Returns:
        ``(width, height)``, each in ``[MIN_SIDE, MAX_SIDE]`` with ``width * height <= MAX_PIXELS``.

    Raises:
        ToolArgumentError: A side that is not an integer or out of range (named), or too many pixels.
    """
    aspect = default[1] / default[0]
    if width is None and height is None:
        scale = min(1.0, math.sqrt(MAX_PIXELS / (default[0] * default[1])))
        w = max(MIN_SIDE, int(default[0] * scale))
        h = max(MIN_SIDE, int(default[1] * scale))
        return min(w, MAX_SIDE), min(h, MAX_SIDE)
    if width is None:
        h = check_int(height, "height", MIN_SIDE, MAX_SIDE)
        w = min(MAX_SIDE, max(MIN_SIDE, round(h / aspect)))
    elif height is None:
        w = check_int(width, "width", MIN_SIDE, MAX_SIDE)
        h = min(MAX_SIDE, max(MIN_SIDE, round(w * aspect)))
    else:
        w = check_int(width, "width", MIN_SIDE, MAX_SIDE)
        h = check_int(height, "height", MIN_SIDE, MAX_SIDE)
    if w * h > MAX_PIXELS:
        raise ToolArgumentError(
            f"width, height: {w}x{h} is {w * h} pixels, more than the {MAX_PIXELS} a view may have (e.g. 640x480)"
        )
    return w, h
