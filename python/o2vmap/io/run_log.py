"""The run folder's ``log.txt``: what ``o2vmap map`` did, one line per frame, with its warnings and errors.

Each line: ``time LEVEL logger: message``. A mapping session (a new run or a ``--resume``) appends to the file:
a start line, one ``frame ...`` line per mapped frame (stage times, the frame's fps and the session's average),
save lines, warnings (``logging`` records of the ``o2vmap`` loggers and Python warnings), an error with its
traceback when the command fails, and a closing line.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

LOG_FILE = "log.txt"
"""Name of the log inside a run folder."""
LOGGER = "o2vmap.run"
"""The logger that :func:`run_log` yields."""
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_STAGES = ("field", "segment", "embed", "integrate", "wait")


@contextmanager
def run_log(run_dir: str | os.PathLike[str], console: bool = True) -> Iterator[logging.Logger]:
    """Append the ``o2vmap`` loggers' records (INFO and above) and Python warnings to ``RUN_DIR/log.txt``.

    While the context is open, records of every ``o2vmap.*`` logger and :func:`warnings.warn` calls go to the
    file (and warnings to stderr when ``console``; errors are the caller's to print). An exception leaving the context is logged as an
    error with its traceback (``KeyboardInterrupt`` as a warning) and re-raised.

    Args:
        run_dir: The run folder (created if missing).
        console: Also print warnings on stderr.

    Yields:
        The ``o2vmap.run`` logger.
    """
    root = Path(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    file_handler = logging.FileHandler(root / LOG_FILE, mode="a", encoding="utf-8")
    file_handler.setFormatter(logging.Formatter(_FORMAT))
    file_handler.setLevel(logging.INFO)
    handlers: list[logging.Handler] = [file_handler]
    if console:
        stderr = logging.StreamHandler(sys.stderr)
        stderr.setFormatter(logging.Formatter("o2vmap: %(levelname)s: %(message)s"))
        stderr.setLevel(logging.WARNING)
        stderr.addFilter(lambda record: record.levelno < logging.ERROR)  # the CLI prints errors itself
        handlers.append(stderr)
    package = logging.getLogger("o2vmap")
    old_level = package.level
    package.setLevel(logging.INFO)
    for handler in handlers:
        package.addHandler(handler)
    log = logging.getLogger(LOGGER)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _log_warning
            yield log
    except KeyboardInterrupt:
        log.warning("interrupted (Ctrl-C)")
        raise
    except BaseException as exc:
        log.error("failed: %s: %s", type(exc).__name__, exc, exc_info=True)
        raise
    finally:
        for handler in handlers:
            package.removeHandler(handler)
            handler.close()
        package.setLevel(old_level)


def frame_line(position: int, total: int, stats: dict[str, Any], session_fps: float) -> str:
    """The log line of one mapped frame.

    Args:
        position: Frames of the run mapped after this one (1-based position in the selection).
        total: Frames in the selection.
        stats: What :meth:`o2vmap.mapper.Mapper.add_frame` returned.
        session_fps: Average frames per second of this mapping session so far.

    Returns:
        E.g. ``frame 12 [3/8] semantic field 0.081s segment 0.004s ... total 0.095s, 10.53 fps (avg 9.80), leaves
        2319, instances 7, perceived: novel (novelty 0.420)``; the schedule's decision comes last: ``perceived:
        REASON`` or ``not perceived: REASON`` with the frame's novelty, and ``replaced waiting frame N`` when the
        frame took the place of a frame waiting for perception.
    """
    seconds = stats.get("seconds", {})
    total_s = float(seconds.get("total", 0.0))
    parts = [f"frame {stats.get('frame', position - 1)} [{position}/{total}]"]
    if stats.get("semantic"):
        parts.append("semantic")
    parts += [f"{k} {float(seconds[k]):.3f}s" for k in _STAGES if k in seconds]
    fps = 1.0 / total_s if total_s > 0 else float("inf")
    line = " ".join(parts) + f" total {total_s:.3f}s, {fps:.2f} fps (avg {session_fps:.2f})"
    extras = [f"{k} {stats[k]}" for k in ("leaves", "instances") if k in stats]
    refused = {k[len("budget_refused_") :]: int(v) for k, v in stats.items() if k.startswith("budget_refused_") and v}
    if stats.get("budget_reached") or refused:  # the memory budget (core.max_leaves / max_feature_bytes) was met
        what = ", ".join(f"{n} {k}" for k, n in sorted(refused.items()))
        extras.append(f"budget met (core.max_leaves / max_feature_bytes){': refused ' + what if what else ''}")
    reason = stats.get("perception")
    if reason:  # the perception schedule's decision (o2vmap.semantic.schedule)
        novelty = stats.get("novelty")
        score = "no measured depth" if novelty is None else f"novelty {float(novelty):.3f}"
        extras.append(f"{'perceived' if stats.get('semantic') else 'not perceived'}: {reason} ({score})")
    if stats.get("replaced") is not None:
        extras.append(f"replaced waiting frame {stats['replaced']}")
    return line + (", " + ", ".join(extras) if extras else "")


def _log_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """``warnings.showwarning`` replacement: the warning becomes a WARNING record of the run logger."""
    logging.getLogger(LOGGER).warning("%s: %s (%s:%d)", category.__name__, message, filename, lineno)
