"""Settings of the tiny end-to-end runs the CLI tests map (a few 64x48 frames, a handful of field iterations)."""

from __future__ import annotations

FRAMES, WIDTH, HEIGHT = 8, 64, 48
"""Frames of the tiny simulated scene and their size."""

TINY_FIELD = [
    "perception.min_mask_area=0",
    "core.instance_min_points=5",
    "semantic_every=2",
    "field.sampling.num_rays=256",
    "field.color_grid.levels=0",
    "field.optim.first_frame_iters=30",
    "field.optim.iters_per_frame=2",
    "field.mesh.subdivisions=4",
    "field.render.n_coarse=12",
]
"""``--set`` values of a fast run: small masks kept, small instances allowed, a tiny field (no color grid)."""

GT_ORACLE = ["perception.segmenter=gt", "perception.embedder=oracle", "perception.background=false"]
"""``--set`` values of ground-truth masks with oracle (SIMULATED) features, perceived in line."""
