"""One scene's evaluation written to its report file: the job of a many-scene ``o2vmap eval`` (serial or on Ray).

The report is the one :func:`o2vmap.eval.runner.run_eval` returns, written as :func:`o2vmap.eval.report.write_report`
writes it, but atomically (a temporary file renamed over the target), so a report file that exists is complete:
an interrupted run leaves no half report that would count as finished.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from o2vmap.eval.report import write_report
from o2vmap.eval.runner import EvalConfig, run_eval

TIMING_KEYS: frozenset[str] = frozenset({"seconds", "map_seconds", "perception_seconds"})
"""Report keys (at any depth) that hold wall times: they differ between any two runs of the same evaluation."""


def evaluate_scene(config: EvalConfig, scene: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Evaluate one scene and write its report atomically.

    Args:
        config: The evaluation's settings (the same for every scene).
        scene: The scene folder (the report's ``scene`` is this path as given).
        out: The report file.

    Returns:
        The report file.
    """
    report = run_eval(scene, config)
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        write_report(report, temporary)
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    return target


def eval_task(config: EvalConfig, task: Any) -> None:
    """The many-scene job: :func:`evaluate_scene` of a :class:`~o2vmap.executors.scenes.SceneTask`."""
    evaluate_scene(config, task.scene, task.out)


def read_report(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """A finished report (a JSON object with ``methods``), or None when the file is missing or not one."""
    try:
        report = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return report if isinstance(report, dict) and isinstance(report.get("methods"), dict) else None


def without_timings(report: Any) -> Any:
    """The report without its wall times (:data:`TIMING_KEYS`): what two runs of one evaluation share exactly."""
    if isinstance(report, dict):
        return {k: without_timings(v) for k, v in report.items() if k not in TIMING_KEYS}
    if isinstance(report, list):
        return [without_timings(v) for v in report]
    return report
