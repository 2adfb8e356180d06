"""Argument parsing shared by the subcommands: image sizes and the ``--set`` option.

Parsers here raise ``ValueError`` naming the argument; the CLI's top level prints it as one ``o2vmap: error:``
line and exits 1.
"""

from __future__ import annotations

import argparse
import re

SET_HELP = (
    "override one setting, dotted from the MapperConfig root (e.g. --set field.optim.iters_per_frame=2, --set "
    "perception.segmenter=felzenszwalb --set perception.segmenters.felzenszwalb.scale=300); repeatable; values "
    "are JSON when they parse (numbers, true/false, null, lists, {...} sections), else text; every value is "
    "checked before anything is written"
)
"""Help text of ``--set`` (the same keys for every command)."""


def add_set_option(parser: argparse.ArgumentParser, help_suffix: str = "") -> None:
    """Add ``--set KEY=VALUE`` (repeatable; into ``args.overrides``), keys dotted from the MapperConfig root.

    Args:
        parser: The command's parser.
        help_suffix: Added to the help text (what the command does with the settings).
    """
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=SET_HELP + (f"; {help_suffix}" if help_suffix else ""),
    )


def parse_size(text: str | None, name: str, minimum: int = 1) -> tuple[int, int] | None:
    """``"WxH"`` -> ``(W, H)``, or None when ``text`` is None.

    Args:
        text: The argument, e.g. ``"320x240"`` (``X`` and spaces around the numbers accepted).
        name: The argument's name for the message (``"--size"``).
        minimum: Smallest accepted width and height.

    Returns:
        ``(width, height)`` or None.

    Raises:
        ValueError: Not two integers >= ``minimum`` joined by ``x`` (the message names ``name``).
    """
    if text is None:
        return None
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not match or int(match.group(1)) < minimum or int(match.group(2)) < minimum:
        raise ValueError(f"{name}: expected WxH with integers >= {minimum} (e.g. 320x240), got {text!r}")
    return int(match.group(1)), int(match.group(2))
