"""Neural implicit geometry and color field on the sparse voxel map (torch).

Corner feature tables indexed by the core's corner ids, decoded by small MLPs into occupancy and color,
rendered
along rays with ``w_i = o_i prod_{j<i} (1 - o_j)``, optimised online by :class:`FieldTrainer`, meshed by
marching
cubes inside the allocated voxels.

The settings (:mod:`o2vmap.field.config`) load no torch: the other names are imported on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from o2vmap.field.config import (
    DecoderConfig,
    EncodingConfig,
    FieldConfig,
    MeshConfig,
    OptimConfig,
    RenderConfig,
    SamplingConfig,
    TableConfig,
)

if TYPE_CHECKING:
    from o2vmap.field.mesh import Mesh, extract_mesh
    from o2vmap.field.model import NeuralField
    from o2vmap.field.rendering import ImageRender, RayRender, ray_weights, render, render_rays, render_samples
    from o2vmap.field.tables import CornerTables
    from o2vmap.field.trainer import FieldTrainer, StepStats

_WHERE: dict[str, str] = {
    "Mesh": "o2vmap.field.mesh",
    "extract_mesh": "o2vmap.field.mesh",
    "NeuralField": "o2vmap.field.model",
    "ImageRender": "o2vmap.field.rendering",
    "RayRender": "o2vmap.field.rendering",
    "ray_weights": "o2vmap.field.rendering",
    "render": "o2vmap.field.rendering",
    "render_rays": "o2vmap.field.rendering",
    "render_samples": "o2vmap.field.rendering",
    "CornerTables": "o2vmap.field.tables",
    "FieldTrainer": "o2vmap.field.trainer",
    "StepStats": "o2vmap.field.trainer",
}
"""Where each torch-using public name lives (imported on first use)."""

__all__ = [
    "CornerTables",
    "DecoderConfig",
    "EncodingConfig",
    "FieldConfig",
    "FieldTrainer",
    "ImageRender",
    "Mesh",
    "MeshConfig",
    "NeuralField",
    "OptimConfig",
    "RayRender",
    "RenderConfig",
    "SamplingConfig",
    "StepStats",
    "TableConfig",
    "extract_mesh",
    "ray_weights",
    "render",
    "render_rays",
    "render_samples",
]


def __getattr__(name: str) -> Any:
    """Import the torch-using names on first use, so the settings (:mod:`o2vmap.field.config`) load no torch."""
    if name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'o2vmap.field' has no attribute {name!r}")
