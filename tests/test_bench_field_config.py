"""``o2vmap bench field``'s settings: the field preset by default, ``--set`` overrides, clear errors."""

from __future__ import annotations

import pytest

from o2vmap.bench.field import field_config
from o2vmap.field import FieldConfig


def test_default_is_the_field_preset():
    cfg = field_config("cpu", [])
    assert cfg == FieldConfig(device="cpu")
    assert cfg.color_grid.levels == 2 and cfg.optim.iters_per_frame == 8 and cfg.optim.first_frame_iters == 15
    assert cfg.sampling.num_rays == 730 and cfg.sampling.n_stratified == 8 and cfg.sampling.hole_rays


def test_overrides_reach_nested_settings():
    cfg = field_config("cpu", ["color_grid.levels=0", "optim.iters_per_frame=6", "seed=3"])
    assert (cfg.color_grid.levels, cfg.optim.iters_per_frame, cfg.seed) == (0, 6, 3)
    assert cfg.sampling.num_rays == FieldConfig().sampling.num_rays


def test_unknown_key_is_named():
    with pytest.raises(ValueError, match="color_grid.nope"):
        field_config("cpu", ["color_grid.nope=1"])
