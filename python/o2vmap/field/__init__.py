"""Neural implicit geometry and color field on the sparse voxel map (torch).

Corner feature tables indexed by the core's corner ids, decoded by small MLPs into occupancy and color,
rendered
along rays with ``w_i = o_i prod_{j<i} (1 - o_j)``, optimised online by :class:`FieldTrainer`, meshed by
marching
cubes inside the allocated voxels.
"""

from __future__ import annotations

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
from o2vmap.field.mesh import Mesh, extract_mesh
from o2vmap.field.model import NeuralField
from o2vmap.field.rendering import ImageRender, RayRender, ray_weights, render, render_rays, render_samples
from o2vmap.field.tables import CornerTables
from o2vmap.field.trainer import FieldTrainer, StepStats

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
