"""``o2vmap bench field``'s settings: the field preset by default, ``--set`` from the MapperConfig root, clear errors."""

from __future__ import annotations

import pytest

from o2vmap.commands.bench_field import field_config
from o2vmap.field import FieldConfig


def _field_only(cfg: FieldConfig) -> FieldConfig:
    """The FieldConfig part of a MapperFieldConfig (drops ``enabled``)."""
    from dataclasses import fields

    return FieldConfig(**{f.name: getattr(cfg, f.name) for f in fields(FieldConfig)})


def test_default_is_the_field_preset():
    cfg = field_config([])
    assert _field_only(cfg) == FieldConfig(device="cpu")
    assert cfg.color_grid.levels == 2 and cfg.optim.iters_per_frame == 8 and cfg.optim.first_frame_iters == 15
    assert cfg.sampling.num_rays == 730 and cfg.sampling.n_stratified == 8 and cfg.sampling.hole_rays


def test_overrides_start_at_the_mapper_config_root():
    cfg = field_config(["field.color_grid.levels=0", "field.optim.iters_per_frame=6", "field.seed=3"])
    assert (cfg.color_grid.levels, cfg.optim.iters_per_frame, cfg.seed) == (0, 6, 3)
    assert cfg.sampling.num_rays == FieldConfig().sampling.num_rays
    assert field_config(["field.sampling.n_stratified=12"], device="cpu").sampling.n_stratified == 12
    assert field_config([], device="cuda:1").device == "cuda:1"


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        (["field.color_grid.nope=1"], "field.color_grid.nope"),
        (["color_grid.levels=0"], "color_grid"),  # the old form, below the field: refused, naming the key
        (["core.voxel_size=0.08"], "only field.* settings apply"),
        (["field.sampling.n_stratified=-1"], "field.sampling.n_stratified"),
        (["field.seed=-1"], "field.seed"),
    ],
)
def test_bad_keys_and_values_are_named(overrides: list[str], named: str):
    with pytest.raises(ValueError, match=named):
        field_config(overrides)
