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


def settings_difference(report: dict[str, Any], config: EvalConfig) -> str | None:
    """The first setting a report was made with that differs from ``config`` (``"key: saved vs asked"``), or None.

    Compared: the backends (the embedder unless ``auto``, which names its choice), the frames, the methods and the
    protocol (rule, threshold, eval_every, preset, semantic_every when set, field, 3D stride), and the segmenter's
    options when given.
    """
    protocol = report.get("protocol", {}) if isinstance(report.get("protocol"), dict) else {}
    asked: list[tuple[str, Any, Any]] = [
        ("segmenter", report.get("segmenter"), config.segmenter),
        ("frames", report.get("frames"), _frames_text(config.frames)),
        ("methods", list(report.get("methods", {})), list(config.methods)),
        ("rule", protocol.get("rule"), config.rule),
        ("threshold", protocol.get("threshold"), config.threshold),
        ("eval_every", protocol.get("eval_every"), config.eval_every),
        ("field_enabled", protocol.get("field_enabled"), config.field_enabled),
        ("stride_3d", protocol.get("stride_3d"), config.stride_3d),
    ]
    if "mapper_config" in report and report["mapper_config"] is not None:
        asked.append(("preset", protocol.get("preset"), config.preset))
        if config.semantic_every is not None:
            asked.append(("semantic_every", protocol.get("semantic_every"), config.semantic_every))
    if config.embedder != "auto":
        asked.append(("embedder", report.get("embedder"), config.embedder))
    if config.segmenter_config:
        asked.append(("segmenter_options", report.get("segmenter_options"), dict(config.segmenter_config)))
    for key, saved, wanted in asked:
        if saved != wanted:
            return f"{key}: {saved!r} there, {wanted!r} asked"
    return None


def _frames_text(frames: slice) -> str:
    """``A:B:S`` as the report writes it (empty parts for None)."""
    return ":".join("" if v is None else str(v) for v in (frames.start, frames.stop, frames.step))


def without_timings(report: Any) -> Any:
    """The report without its wall times (:data:`TIMING_KEYS`): what two runs of one evaluation share exactly."""
    if isinstance(report, dict):
        return {k: without_timings(v) for k, v in report.items() if k not in TIMING_KEYS}
    if isinstance(report, list):
        return [without_timings(v) for v in report]
    return report
