"""The evaluation report: a printed table and the JSON file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def format_table(report: dict[str, Any]) -> str:
    """A plain-text table: one row per method (mean IoU, 3D scores, time), one column per query.

    Args:
        report: The dict returned by :func:`o2vmap.eval.runner.run_eval`.

    Returns:
        The table, with a header line naming scene, backends and frames.
    """
    methods: dict[str, dict[str, Any]] = report["methods"]
    texts = [q["text"] for q in report.get("queries", [])]
    if not texts and methods:
        texts = list(next(iter(methods.values()))["per_query"])
    simulated = " (SIMULATED features)" if report.get("embedder_simulated") else ""
    noise = report.get("perception_noise") or {}
    if noise.get("label_noise") or noise.get("feature_noise"):
        simulated += f" with label noise {noise['label_noise']:g}, feature noise {noise['feature_noise']:g}"
    lines = [
        f"scene {report.get('scene', '?')}: embedder {report['embedder']}{simulated}, segmenter "
        f"{report['segmenter']}, frames {report['frames']} ({report.get('mapped_frames', '?')} mapped, "
        f"{report.get('evaluated_frames', '?')} evaluated), {report['seconds']:.1f} s",
        f"perception (shared by all methods, counted in the first method that needs a frame): "
        f"{report.get('perception_seconds', float('nan')):.1f} s on {report.get('perception_frames', '?')} frames; "
        f"rule {report.get('protocol', {}).get('rule', '?')}",
    ]
    header = ["method", "mIoU2d", "mIoU3d", "mAcc3d", "fwIoU3d", "sec"] + [_short(t) for t in texts]
    rows = [header]
    for name, entry in methods.items():
        row = [
            name,
            _num(entry.get("mean_iou")),
            _num(entry.get("miou3d")),
            _num(entry.get("macc3d")),
            _num(entry.get("fwiou3d")),
            f"{entry.get('seconds', float('nan')):.1f}",
        ]
        row += [_num(entry["per_query"].get(t)) for t in texts]
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for k, row in enumerate(rows):
        lines.append(
            "  ".join(
                cell.rjust(w) if i else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths, strict=True))
            )
        )
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_report(report: dict[str, Any], path: Path | str) -> Path:
    """Write the report as JSON (NaN and infinities become null).

    Args:
        report: The report dict.
        path: Output file; parent folders are created.

    Returns:
        The path written.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_clean(report), indent=2, sort_keys=False) + "\n")
    return out


def _clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _short(text: str, width: int = 12) -> str:
    return text if len(text) <= width else text[: width - 1] + "~"
