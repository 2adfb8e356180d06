"""The settings checks: every type kind, ranges, nested keys, unknown keys, cross checks, old-format config dicts."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import pytest

from o2vmap.config import CoreConfig, MapperConfig
from o2vmap.config_schema import (
    Checked,
    ConfigError,
    MinLength,
    NonNegativeInt,
    Pattern,
    PositiveFloat,
    PositiveInt,
    PowerOfTwo,
    Range,
    Share,
    build,
    describe,
    field_hint,
    validate,
)
from o2vmap.field.config import FieldConfig, OptimConfig, SamplingConfig
from o2vmap.io.config_file import build_config, parse_value
from o2vmap.perception.config import (
    EMBEDDER_CONFIGS,
    EMBEDDER_NAMES,
    SEGMENTER_CONFIGS,
    SEGMENTER_NAMES,
    FelzenszwalbConfig,
    MobileSamConfig,
)
from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS

OLD = json.loads((Path(__file__).parent / "data" / "mapper_config_before_typed_backends.json").read_text())
"""``MapperConfig.to_dict()`` as the code before the typed backend settings wrote it (see its ``_about``)."""


@dataclass
class Inner(Checked):
    count: PositiveInt = 1
    ratio: Share = 0.5


@dataclass
class Outer(Checked):
    flag: bool = False
    number: float = 1.0
    positive: PositiveFloat = 2.0
    whole: int = 3
    name: str = "a"
    kind: Literal["x", "y"] = "x"
    maybe: NonNegativeInt | None = None
    items: tuple[int, ...] = (1, 2)
    pair: tuple[str, float] = ("p", 0.0)
    words: Annotated[tuple[str, ...], MinLength(1)] = ("w",)
    size: Annotated[int, PowerOfTwo()] = 8
    tag: Annotated[str, Pattern(r"[a-z]+", "a lowercase word")] = "ok"
    bounded: Annotated[float, Range(gt=0, lt=10)] = 5.0
    inner: Inner = field(default_factory=Inner)


# one row per type kind: (key, bad value, what the message must say)
BAD_VALUES = [
    ("flag", "maybe", "expected true or false, got 'maybe'"),
    ("flag", 1, "expected true or false, got 1"),
    ("number", "abc", "expected a number, got 'abc'"),
    ("number", [1, 2], "expected a number, got [1, 2]"),
    ("number", True, "expected a number, got True"),
    ("number", float("nan"), "(finite)"),
    ("number", float("inf"), "(finite)"),
    ("positive", 0, "expected a number > 0, got 0"),
    ("positive", -1.5, "expected a number > 0, got -1.5"),
    ("whole", 2.5, "expected an integer, got 2.5"),
    ("whole", "3", "expected an integer, got '3'"),
    ("whole", False, "expected an integer, got False"),
    ("name", 3, "expected a text, got 3"),
    ("name", None, "expected a text, got None"),
    ("kind", "z", "expected one of 'x', 'y', got 'z'"),
    ("maybe", -1, "expected an integer >= 0 or null, got -1"),
    ("maybe", "none", "expected an integer >= 0 or null, got 'none'"),
    ("items", 5, "expected a list of (an integer), got 5"),
    ("items", "12", "expected a list of (an integer), got '12'"),
    ("pair", ("p",), "expected a list of 2 values"),
    ("words", (), "that is not empty, got ()"),
    ("size", 12, "that is a power of two, got 12"),
    ("tag", "Bad Word", "expected a lowercase word, got 'Bad Word'"),
    ("bounded", 10, "expected a number in (0, 10), got 10"),
    ("inner", 3, "expected a section (Inner), got 3"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD_VALUES)
def test_every_kind_of_bad_value_is_refused_naming_the_key(key: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        Outer(**{key: value})
    assert caught.value.key == key and str(caught.value).startswith(f"{key}: ")
    assert message in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_element_errors_name_the_index() -> None:
    with pytest.raises(ConfigError, match=r"^items\[1\]: expected an integer, got 'b'"):
        Outer(items=(1, "b"))
    with pytest.raises(ConfigError, match=r"^pair\[1\]: expected a number, got 'q'"):
        Outer(pair=("p", "q"))


def test_good_values_are_normalised() -> None:
    o = Outer(number=2, positive=3, items=[4, 5], pair=["q", 1], maybe=None, inner={"count": 2})
    assert o.number == 2.0 and isinstance(o.number, float) and isinstance(o.positive, float)
    assert o.items == (4, 5) and o.pair == ("q", 1.0) and isinstance(o.pair[1], float)
    assert o.inner == Inner(count=2) and Outer(maybe=0).maybe == 0


def test_nested_sections_name_the_dotted_key() -> None:
    with pytest.raises(ConfigError, match=r"^inner\.count: expected an integer >= 1, got 0"):
        Outer(inner={"count": 0})
    with pytest.raises(ConfigError, match=r"^inner\.ratio: expected a number in \[0, 1\], got 1\.5"):
        build(Outer, {"inner": {"ratio": 1.5}})
    with pytest.raises(ConfigError, match=r"^top\.inner\.count:"):
        build(Outer, {"inner": {"count": -3}}, "top")
    with pytest.raises(ConfigError, match=r"^inner\.nope: unknown key \(known in inner: count, ratio\)"):
        build(Outer, {"inner": {"nope": 1}})
    with pytest.raises(ConfigError, match=r"^nope: unknown key \(known in the config: flag, number"):
        build(Outer, {"nope": 1})
    with pytest.raises(ConfigError, match=r"^inner: expected a section"):
        build(Outer, {"inner": [1]})


def test_an_instance_of_a_base_class_becomes_the_subclass() -> None:
    config = MapperConfig()
    field_config = FieldConfig(seed=3)
    field_config.enabled = False  # type: ignore[attr-defined]
    config.field = field_config  # type: ignore[assignment]
    config.validate()
    assert type(config.field).__name__ == "MapperFieldConfig" and config.field.seed == 3 and not config.field.enabled
    config.field = FieldConfig(optim=OptimConfig(iters_per_frame=2))  # type: ignore[assignment]
    assert config.validate().field.enabled and config.field.optim.iters_per_frame == 2
    config.field = FieldConfig()  # type: ignore[assignment]
    config.field.optim.iters_per_frame = 0
    with pytest.raises(ValueError, match=r"^field\.optim\.iters_per_frame: expected an integer >= 1, got 0"):
        config.validate()


def test_changes_in_place_are_caught_by_validate() -> None:
    o = Outer()
    o.inner.count = -1
    with pytest.raises(ConfigError, match=r"^cfg\.inner\.count: expected an integer >= 1, got -1"):
        validate(o, "cfg")
    config = MapperConfig()
    config.field.optim.iters_per_frame = 0
    with pytest.raises(ValueError, match=r"^field\.optim\.iters_per_frame: expected an integer >= 1, got 0"):
        config.validate()


def test_cross_checks_name_a_key() -> None:
    with pytest.raises(ConfigError, match=r"^near: expected near < far"):
        SamplingConfig(near=9.0, far=8.0)
    with pytest.raises(ConfigError, match=r"^n_stratified: expected n_stratified \+ n_surface >= 1"):
        SamplingConfig(n_stratified=0, n_surface=0)
    assert FieldConfig(decoder={"skips": [5], "num_layers": 2}).decoder.skips == (5,)  # ignored, as saved runs hold
    with pytest.raises(ConfigError, match=r"^core\.depth_min: expected depth_min < depth_max"):
        MapperConfig.from_dict({"core": {"depth_min": 5.0, "depth_max": 4.0}})


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"core": {"voxel_size": "abc"}}, "core.voxel_size"),
        ({"core": {"voxel_size": 0.0}}, "core.voxel_size"),
        ({"core": {"max_depth": 7}}, "core.max_depth"),
        ({"core": {"merge_threshold": 1.5}}, "core.merge_threshold"),
        ({"core": {"feature_precision": "f64"}}, "core.feature_precision"),
        ({"core": {"instance_min_points": -1}}, "core.instance_min_points"),
        ({"field": {"enabled": "maybe"}}, "field.enabled"),
        ({"field": {"optim": {"iters_per_frame": -1}}}, "field.optim.iters_per_frame"),
        ({"field": {"sampling": {"n_stratified": -1}}}, "field.sampling.n_stratified"),
        ({"field": {"sampling": {"current_fraction": 2}}}, "field.sampling.current_fraction"),
        ({"field": {"color_grid": {"table_size": 1000}}}, "field.color_grid.table_size"),
        ({"field": {"seed": -1}}, "field.seed"),
        ({"field": {"device": "gpu"}}, "field.device"),
        ({"perception": {"segmenter": "nope"}}, "perception.segmenter"),
        ({"perception": {"embedder": "sam"}}, "perception.embedder"),
        ({"perception": {"min_mask_area": 1.0}}, "perception.min_mask_area"),
        ({"perception": {"segmenters": {"mobilesam": {"points_per_side": 0}}}}, "perception.segmenters.mobilesam"),
        ({"perception": {"segmenters": {"felzenszwalb": {"nope": 1}}}}, "perception.segmenters.felzenszwalb.nope"),
        ({"perception": {"embedders": {"conse": {"background": [1, 2, 300]}}}}, "perception.embedders.conse"),
        ({"perception": {"embedders": {"oracle": {"class_template": "no slot"}}}}, "perception.embedders.oracle"),
        ({"query": {"negatives": []}}, "query.negatives"),
        ({"query": {"negatives": ["object", ""]}}, r"query.negatives\[1\]"),
        ({"query": {"render_source": "camera"}}, "query.render_source"),
        ({"semantic_every": "ten"}, "semantic_every"),
        ({"semantic_every": 0}, "semantic_every"),
        ({"ablation": "none"}, "ablation"),
        ({"num_threads": -2}, "num_threads"),
    ],
)
def test_mapper_config_refuses_bad_values(data: dict, key: str) -> None:
    with pytest.raises(ValueError, match="^" + key.replace(".", r"\.")):
        MapperConfig.from_dict(data)


def test_every_field_has_a_checked_type() -> None:
    """No setting is left unchecked: every hint is one the checker understands (no ``Any`` / free dicts)."""
    from dataclasses import fields, is_dataclass

    def walk(cls: type, prefix: str) -> list[str]:
        out = []
        for f in fields(cls):
            hint = field_hint(cls, f.name)
            text = describe(hint)
            assert "Any" not in text and "dict" not in text, f"{prefix}{f.name}: {text}"
            if is_dataclass(hint):
                out += walk(hint, f"{prefix}{f.name}.")
            else:
                out.append(f"{prefix}{f.name}")
        return out

    keys = walk(MapperConfig, "")
    assert "perception.segmenters.felzenszwalb.scale" in keys and "field.optim.iters_per_frame" in keys
    assert len(keys) > 100


def test_backend_names_are_the_registry_lists() -> None:
    assert SEGMENTERS == SEGMENTER_NAMES == tuple(SEGMENTER_CONFIGS) == ("mobilesam", "sam", "felzenszwalb", "gt")
    assert EMBEDDERS == EMBEDDER_NAMES == tuple(EMBEDDER_CONFIGS) == ("auto", "clip", "conse", "oracle")
    assert describe(field_hint(MapperConfig, "perception.segmenter")) == "one of " + ", ".join(
        repr(n) for n in SEGMENTERS
    )


def test_presets_keep_their_values_per_backend() -> None:
    cpu = MapperConfig.preset("cpu")
    assert cpu.perception.segmenters.mobilesam == MobileSamConfig(
        points_per_side=8, device="cpu", pad_to_square=True, encoder_int8=True
    )
    assert cpu.perception.segmenter_config() is cpu.perception.segmenters.mobilesam
    switched = build_config("cpu", None, ["perception.segmenter=felzenszwalb"])
    assert switched.perception.segmenters.mobilesam.points_per_side == 8  # kept, unused
    assert switched.perception.segmenter_config() == FelzenszwalbConfig()
    tuned = build_config(
        "cpu", None, ["perception.segmenter=felzenszwalb", "perception.segmenters.felzenszwalb.scale=300"]
    )
    assert tuned.perception.segmenter_config().scale == 300.0
    paper = MapperConfig.preset("paper")
    assert (
        paper.perception.segmenter_config().points_per_side == 32
        and paper.perception.segmenter_config().device == "cuda"
    )
    assert paper.perception.embedders.clip.model_name == "ViT-B-16" and paper.perception.embedders.clip.device == "cuda"
    for preset in (cpu, paper, MapperConfig()):
        assert MapperConfig.from_dict(json.loads(json.dumps(preset.to_dict()))) == preset


@pytest.mark.parametrize("name", ["cpu", "paper", "default"])
def test_old_format_config_dicts_load(name: str) -> None:
    old = OLD[name]
    assert "segmenter_options" in old["perception"] and "segmenters" not in old["perception"]
    config = MapperConfig.from_dict(old)
    reference = MapperConfig() if name == "default" else MapperConfig.preset(name)
    new, ref = config.to_dict(), reference.to_dict()
    # everything but the settings of backends the preset does not use is the same
    for section in ("field", "query"):
        assert new[section] == ref[section]
    # the saved split settings are kept as they were written (the defaults changed since: depth 3, 2 pixels)
    kept = ("max_depth", "split_min_pixels")
    assert {k: v for k, v in new["core"].items() if k not in kept} == {
        k: v for k, v in ref["core"].items() if k not in kept
    }
    assert all(new["core"][k] == old["core"][k] for k in kept if k in old["core"])
    for key in ("semantic_every", "field_allocate_stride", "ablation", "num_threads"):
        assert new[key] == ref[key]
    p, r = config.perception, reference.perception
    assert (p.segmenter, p.embedder, p.max_side, p.background) == (r.segmenter, r.embedder, r.max_side, r.background)
    segmenter = p.segmenter_config()
    if name == "cpu":  # a saved config keeps segmenting as it did: float encoder (today's: int8)
        assert (segmenter.pad_to_square, segmenter.encoder_int8) == (True, False)
        assert (r.segmenter_config().pad_to_square, r.segmenter_config().encoder_int8) == (True, True)
        segmenter.encoder_int8 = True
    assert segmenter == r.segmenter_config()
    assert p.embedder_kwargs() == r.embedder_kwargs()
    # a config saved before the perception schedule keeps perceiving as it did: every semantic_every-th frame
    assert (p.schedule, p.when_busy) == ("every", "wait")
    if name == "cpu":  # the same as today's preset but for the schedule (today's: the novelty rule, never waiting)
        p.schedule, p.when_busy, p.novelty = r.schedule, r.when_busy, r.novelty
        assert config == reference.replace(core=type(reference.core)(**new["core"]))


def test_old_format_options_go_to_their_backends() -> None:
    config = MapperConfig.from_dict(OLD["auto_options"])  # auto embedder + felzenszwalb, with options
    p = config.perception
    assert p.segmenter == "felzenszwalb" and p.segmenters.felzenszwalb.scale == 300.0
    assert p.embedder == "auto" and p.embedders.clip.model_name == "ViT-B-32" and p.embedders.conse.top_t == 5
    assert p.embedders.clip.device == p.embedders.conse.device == "cpu"
    gt = MapperConfig.from_dict(OLD["gt_oracle"])
    assert gt.perception.segmenter == "gt" and gt.perception.embedders.oracle.noise == 0.2


@pytest.mark.parametrize(
    ("perception", "key"),
    [
        ({"segmenter": "gt", "segmenter_options": {"scale": 1}}, "perception.segmenter_options.scale"),
        ({"segmenter": "mobilesam", "segmenter_options": {"scale": 1}}, "perception.segmenter_options.scale"),
        ({"embedder": "auto", "embedder_options": {"nope": 1}}, "perception.embedder_options.nope"),
        ({"embedder": "conse", "embedder_options": {"top_t": 0}}, "perception.embedders.conse.top_t"),
        ({"segmenter_options": []}, "perception.segmenter_options"),
    ],
)
def test_bad_old_format_options_are_named(perception: dict, key: str) -> None:
    with pytest.raises(ValueError, match="^" + key.replace(".", r"\.")):
        MapperConfig.from_dict({"perception": perception})


def test_command_line_values_follow_the_setting_type() -> None:
    assert parse_value("3", field_hint(OptimConfig, "iters_per_frame")) == 3
    assert parse_value("true", field_hint(MapperConfig, "field.enabled")) is True
    assert parse_value("123", field_hint(MapperConfig, "field.device")) == "123"  # a text setting keeps its text
    assert parse_value("null", field_hint(MapperConfig, "perception.segmenters.sam.checkpoint")) is None
    assert parse_value("null", field_hint(MapperConfig, "field.device")) == "null"
    assert parse_value("[1, 2]", field_hint(MapperConfig, "core.voxel_size")) == [1, 2]
    assert parse_value("abc", field_hint(MapperConfig, "core.voxel_size")) == "abc"


def test_build_config_names_the_source(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^--set core\.voxel_size: expected a number in \(0\.001, 100\], got 'abc'$"):
        build_config("cpu", None, ["core.voxel_size=abc"])
    with pytest.raises(ValueError, match=r"^--set core\.nope: unknown key \(known in core: voxel_size"):
        build_config("cpu", None, ["core.nope=1"])
    with pytest.raises(ValueError, match=r"^--set core\.voxel_size\.x: core\.voxel_size is a value, not a section"):
        build_config("cpu", None, ["core.voxel_size.x=1"])
    with pytest.raises(ValueError, match=r"^--set core\.depth_min: expected depth_min < depth_max"):
        build_config("cpu", None, ["core.depth_max=0.01"])  # the check names the other key; the source is --set
    cfg = build_config("cpu", None, ['core={"voxel_size": 0.08}', "field.optim={}"])
    assert cfg.core.voxel_size == 0.08 and cfg.core.max_depth == CoreConfig().max_depth
    toml = tmp_path / "c.toml"
    toml.write_text("[field.optim]\niters_per_frame = -1\n")
    with pytest.raises(ValueError, match=rf"^--config {toml}: field\.optim\.iters_per_frame: expected an integer >= 1"):
        build_config(None, toml)
    # the later --set wins over the file, and then the file is not blamed
    assert build_config(None, toml, ["field.optim.iters_per_frame=4"]).field.optim.iters_per_frame == 4
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("perception:\n  segmenter: felzenszwalb\n  segmenters:\n    felzenszwalb:\n      scale: 250\n")
    assert build_config("cpu", yaml_file).perception.segmenter_config().scale == 250.0
    for text, message in (("field: [1", "cannot parse"), ("- 1\n- 2\n", "expected a table"), ("nope: 1\n", "nope")):
        yaml_file.write_text(text)
        with pytest.raises(ValueError, match=rf"^--config {yaml_file}: .*{message}"):
            build_config(None, yaml_file)
    json_file = tmp_path / "c.json"
    json_file.write_text('{"perception": {"segmenter_options": {}}}')
    with pytest.raises(ValueError, match=rf"^--config {json_file}: perception\.segmenter_options: unknown key"):
        build_config(None, json_file)
    with pytest.raises(FileNotFoundError, match="--config: file not found"):
        build_config(None, tmp_path / "missing.toml")
    with pytest.raises(ValueError, match=r"--config .*\.ini: expected a \.json, \.toml"):
        (tmp_path / "c.ini").write_text("x")
        build_config(None, tmp_path / "c.ini")
