"""One summary image per query: the camera image | the map's relevance | the ground truth, side by side.

:func:`summary_image` composes three labelled panels of one view, each at least ``min_size`` (320x240 by default;
smaller views are scaled up, nearest neighbour for masks):

- the RGB frame;
- the map's relevance of the query (JET colormap over the RGB), with the predicted mask's outline in white;
- the ground truth: the query's target pixels tinted green over the RGB.

A caption under the panels holds the query, its IoU and the decision rule. Plain numpy + cv2, no windows.
"""

from __future__ import annotations

import numpy as np

CAPTION_HEIGHT = 28
"""Rows of the caption strip under the panels (pixels)."""


def _scale(width: int, height: int, min_size: tuple[int, int]) -> float:
    """Smallest factor >= 1 that brings ``(width, height)`` to at least ``min_size`` in both directions."""
    return max(1.0, min_size[0] / width, min_size[1] / height)


def _label(panel: np.ndarray, text: str) -> np.ndarray:
    """The panel (BGR uint8) with ``text`` on a dark strip at its top."""
    import cv2

    out = panel.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 18), (0, 0, 0), thickness=-1)
    cv2.putText(out, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def summary_image(
    rgb: np.ndarray,
    relevance: np.ndarray,
    predicted: np.ndarray,
    target: np.ndarray,
    text: str,
    caption: str,
    min_size: tuple[int, int] = (320, 240),
) -> np.ndarray:
    """The summary image of one query at one view (BGR uint8, for ``cv2.imwrite``).

    Args:
        rgb: uint8 ``(H, W, 3)`` RGB frame.
        relevance: float ``(h, w)`` relevance in [0, 1] (any size; resized to the panel).
        predicted: bool ``(h, w)`` predicted mask (any size; resized to the panel).
        target: bool ``(H', W')`` ground-truth mask of the query (any size; resized to the panel).
        text: The query (panel titles).
        caption: Line under the panels (e.g. the IoU and the rule).
        min_size: Smallest ``(width, height)`` of each panel.

    Returns:
        uint8 ``(h_p + CAPTION_HEIGHT, 3 w_p, 3)`` with ``w_p >= min_size[0]``, ``h_p >= min_size[1]``.

    Raises:
        ValueError: An argument of the wrong shape (naming it).
    """
    import cv2

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected (H, W, 3), got shape {rgb.shape}")
    for name, array in (("relevance", relevance), ("predicted", predicted), ("target", target)):
        if np.asarray(array).ndim != 2:
            raise ValueError(f"{name}: expected (H, W), got shape {np.asarray(array).shape}")
    height, width = rgb.shape[:2]
    factor = _scale(width, height, min_size)
    size = (round(width * factor), round(height * factor))
    base = cv2.resize(np.ascontiguousarray(rgb[..., ::-1]).astype(np.uint8), size, interpolation=cv2.INTER_LINEAR)

    def mask_at(mask: np.ndarray) -> np.ndarray:
        return cv2.resize(np.asarray(mask, np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0

    rel = cv2.resize(np.nan_to_num(np.asarray(relevance, np.float32)), size, interpolation=cv2.INTER_LINEAR)
    heat = cv2.applyColorMap(np.clip(rel * 255.0, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)
    relevance_panel = cv2.addWeighted(base, 0.35, heat, 0.65, 0.0)
    outline = mask_at(predicted).astype(np.uint8)
    edge = cv2.morphologyEx(outline, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    relevance_panel[edge] = (255, 255, 255)
    truth = mask_at(target)
    truth_panel = base.copy()
    green = np.array([0, 200, 0], np.float32)
    truth_panel[truth] = (0.45 * truth_panel[truth] + 0.55 * green).astype(np.uint8)
    panels = [
        _label(base, "RGB"),
        _label(relevance_panel, f"relevance: {text} (outline: predicted)"),
        _label(truth_panel, f"ground truth: {text}"),
    ]
    row = np.concatenate(panels, axis=1)
    strip = np.zeros((CAPTION_HEIGHT, row.shape[1], 3), np.uint8)
    cv2.putText(strip, caption, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([row, strip], axis=0)
