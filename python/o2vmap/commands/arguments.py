"""Argument parsing shared by the subcommands: image sizes, the ``--set`` option and the oracle's noise options.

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


def add_noise_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--label-noise P`` and ``--feature-noise S`` (the oracle embedder's per-frame mistakes).

    Args:
        parser: The subcommand's parser.
    """
    parser.add_argument(
        "--label-noise",
        type=float,
        default=None,
        metavar="P",
        help="oracle embedder: each mask of each frame gets another class's feature with probability P in [0, 1] "
        "(default 0; = --set perception.embedders.oracle.label_noise=P)",
    )
    parser.add_argument(
        "--feature-noise",
        type=float,
        default=None,
        metavar="S",
        help="oracle embedder: Gaussian noise of std S >= 0 added to each unit feature (default 0; = --set "
        "perception.embedders.oracle.feature_noise=S)",
    )


def check_noise_options(args: argparse.Namespace, embedder: str | None) -> None:
    """Refuse noise options out of range or for an embedder other than the oracle.

    Args:
        args: The parsed arguments (``label_noise``, ``feature_noise``: None when not given).
        embedder: The embedder the command will run; None: check the ranges only.

    Raises:
        ValueError: Naming the option, what was expected and what was given.
    """
    for option, value, ok, expected in (
        ("--label-noise", args.label_noise, lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]"),
        ("--feature-noise", args.feature_noise, lambda v: v >= 0.0, "a standard deviation >= 0"),
    ):
        if value is None:
            continue
        if not ok(value):
            raise ValueError(f"{option}: expected {expected}, got {value}")
        if embedder is not None and embedder != "oracle":
            raise ValueError(f"{option}: applies to the oracle embedder (--embedder oracle), not {embedder!r}")
