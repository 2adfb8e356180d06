"""MapperConfig from a preset, a config file (JSON, TOML or YAML) and dotted ``key=value`` overrides.

Keys are dotted paths from the :class:`~o2vmap.config.MapperConfig` root, the same for every command
(``core.voxel_size``, ``field.optim.iters_per_frame``, ``perception.segmenters.felzenszwalb.scale``, ...). Every
value is checked when the config is built (:mod:`o2vmap.config_schema`); an unknown key or a bad value raises a
``ValueError`` naming where it came from (``--set`` or the config file), the key, the value and what is expected,
before anything is written.
"""

from __future__ import annotations

import copy
import json
import os
import typing
from pathlib import Path
from typing import Any, Literal

from o2vmap.config import MapperConfig
from o2vmap.config_schema import ConfigError, build, field_hint


def read_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a (partial) config file: ``.json``, ``.toml`` or ``.yaml`` / ``.yml`` (needs PyYAML).

    Raises:
        FileNotFoundError: The file does not exist.
        ValueError: Unknown suffix or unparsable contents (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--config: file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"--config {path}: not a UTF-8 text file ({exc.reason})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            data = json.loads(text)
        elif suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            raise ValueError(f"--config {path}: expected a .json, .toml, .yaml or .yml file")
    except ValueError as exc:
        if str(exc).startswith("--config"):
            raise
        raise ValueError(f"--config {path}: cannot parse: {_one_line(exc)}") from None
    except Exception as exc:  # parser errors of yaml (not ValueErrors)
        raise ValueError(f"--config {path}: cannot parse: {_one_line(exc)}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path}: expected a table / mapping of settings at the top level")
    return data


def parse_value(text: str, hint: Any = Any) -> Any:
    """A command-line value for a setting of type ``hint``.

    A text setting (``str``, ``Literal`` of texts, optionally ``| None``) takes the text as it is (``null`` /
    ``none`` give None where None is allowed); any other takes JSON when it parses (numbers, true/false, null,
    lists, ``{...}`` sections), else the text (which the check then refuses, naming the key).
    """
    lowered = text.strip().lower()
    if _is_text(hint):
        if lowered in ("none", "null") and _allows_none(hint):
            return None
        return text
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def build_config(
    preset: str | None = None,
    config_file: str | os.PathLike[str] | None = None,
    overrides: list[str] | None = None,
) -> MapperConfig:
    """The effective config: preset (or defaults), then the file's values, then ``--set`` overrides.

    Args:
        preset: ``cpu`` / ``paper`` or None for ``MapperConfig()``.
        config_file: Optional partial config file.
        overrides: ``"section.key=value"`` strings, dotted from the MapperConfig root.

    Returns:
        The validated config.

    Raises:
        ValueError: An unknown key or an invalid value; the message names its source (``--set`` or the file),
            the key, the value and what is expected.
    """
    base = MapperConfig.preset(preset) if preset else MapperConfig()
    tree = copy.deepcopy(base.to_dict())
    origins: dict[str, str] = {}
    if config_file is not None:
        source = f"--config {config_file}:"
        data = read_config_file(config_file)
        try:
            _merge(tree, data, "", origins, source)
        except ConfigError as exc:
            raise ValueError(f"{source} {exc}{_old_form_hint(exc.key)}") from None
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"--set {item}: expected key=value (e.g. field.optim.iters_per_frame=2)")
        key, text = (part.strip() for part in item.split("=", 1))
        if not key:
            raise ValueError(f"--set {item}: expected key=value (e.g. field.optim.iters_per_frame=2)")
        try:
            hint = field_hint(MapperConfig, key)
            _set(tree, key, parse_value(text, hint))
        except ConfigError as exc:
            raise ValueError(f"--set {exc}{_old_form_hint(exc.key)}") from None
        origins = {k: v for k, v in origins.items() if not (k == key or k.startswith(key + "."))}
        origins[key] = "--set"
    try:
        return build(MapperConfig, tree)
    except ConfigError as exc:
        raise ValueError(f"{_origin(exc.key, origins)} {exc}".lstrip()) from None


def _old_form_hint(key: str) -> str:
    """A pointer to the typed settings for the free option dicts of earlier versions."""
    for old, new in (("segmenter_options", "segmenters"), ("embedder_options", "embedders")):
        if key.startswith(f"perception.{old}"):
            return f"; backend settings are now perception.{new}.<backend>.<setting>, e.g. perception.{new}." + (
                "mobilesam.points_per_side=8" if new == "segmenters" else "clip.model_name=ViT-B-16"
            )
    return ""


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    """Put ``value`` at ``dotted`` in the config tree (the key was checked by :func:`field_hint`)."""
    parts = dotted.split(".")
    node = tree
    for name in parts[:-1]:
        node = node[name]
    if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
        _merge(node[parts[-1]], value, dotted + ".", {}, "")  # a {...} section updates the keys it names
    else:
        node[parts[-1]] = value


def _merge(tree: dict[str, Any], data: dict[str, Any], prefix: str, origins: dict[str, str], source: str) -> None:
    """Merge a partial tree into ``tree``; every key must exist there (ConfigError naming the unknown one)."""
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in tree:
            where = prefix[:-1] or "the config"
            raise ConfigError(dotted, f"unknown key (known in {where}: {', '.join(tree)})")
        if isinstance(value, dict) and isinstance(tree[key], dict):
            _merge(tree[key], value, dotted + ".", origins, source)
        else:
            tree[key] = value
            origins[dotted] = source


def _origin(key: str, origins: dict[str, str]) -> str:
    """Where the value at ``key`` came from (``--set``, the config file, or ``config:``).

    The recorded key at or above it, else one below it, else one in its section (a check of two settings names
    one of them).
    """
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        found = origins.get(".".join(parts[:n]))
        if found is not None:
            return found
    for prefix in [key + "."] + ([".".join(parts[:-1]) + "."] if len(parts) > 1 else []):
        near = [v for k, v in origins.items() if k.startswith(prefix)]
        if near:
            return near[-1]
    return "config:"


def _is_text(hint: Any) -> bool:
    base = _strip(hint)
    if base is str:
        return True
    if typing.get_origin(base) is Literal:
        return all(isinstance(a, str) for a in typing.get_args(base))
    if typing.get_origin(base) in (typing.Union, _union_type()):
        args = [a for a in typing.get_args(base) if a is not type(None)]
        return len(args) == 1 and _is_text(args[0])
    return False


def _allows_none(hint: Any) -> bool:
    base = _strip(hint)
    return typing.get_origin(base) in (typing.Union, _union_type()) and type(None) in typing.get_args(base)


def _strip(hint: Any) -> Any:
    while typing.get_origin(hint) is typing.Annotated:
        hint = typing.get_args(hint)[0]
    return hint


def _union_type() -> Any:
    import types

    return types.UnionType


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())
