"""MapperConfig from a preset, a config file (JSON, TOML or YAML) and dotted ``key=value`` overrides."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

from o2vmap.config import MapperConfig


def read_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a (partial) config file: ``.json``, ``.toml`` or ``.yaml`` / ``.yml`` (needs PyYAML).

    Raises:
        FileNotFoundError: The file does not exist.
        ValueError: Unknown suffix or unparsable contents (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config: file not found: {path}")
    text = path.read_text(encoding="utf-8")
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
            raise ValueError(f"config: {path}: expected a .json, .toml, .yaml or .yml file")
    except ValueError:
        raise
    except Exception as exc:  # parser errors of tomllib / yaml
        raise ValueError(f"config: {path}: cannot parse: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config: {path}: expected a table/mapping at the top level")
    return data


def parse_value(text: str) -> Any:
    """A command-line value: JSON when it parses (numbers, true/false, null, lists, quoted strings), else text."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set(tree: dict[str, Any], dotted: str, value: Any, source: str) -> None:
    parts = dotted.split(".")
    node: Any = tree
    for depth, key in enumerate(parts):
        where = ".".join(parts[:depth]) or "the config"
        if not isinstance(node, dict):
            raise ValueError(f"{source} {dotted}: {where} is not a section")
        last = depth == len(parts) - 1
        free = depth > 0 and parts[depth - 1].endswith("_options")  # free-form keyword dicts
        if key not in node and not free:
            known = ", ".join(sorted(node))
            raise ValueError(f"{source} {dotted}: unknown key {key!r} in {where} (known: {known})")
        if last:
            node[key] = value
        else:
            node = node.setdefault(key, {}) if free else node[key]


def _merge(tree: dict[str, Any], data: dict[str, Any], source: str, prefix: str = "") -> None:
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        current = tree.get(key) if isinstance(tree, dict) else None
        if isinstance(value, dict) and isinstance(current, dict) and not key.endswith("_options"):
            _merge(current, value, source, dotted + ".")
        else:
            _set_at(tree, key, value, source, dotted)


def _set_at(node: dict[str, Any], key: str, value: Any, source: str, dotted: str) -> None:
    if key not in node:
        raise ValueError(f"{source} {dotted}: unknown key {key!r} (known: {', '.join(sorted(node))})")
    node[key] = value


def build_config(
    preset: str | None = None,
    config_file: str | os.PathLike[str] | None = None,
    overrides: list[str] | None = None,
) -> MapperConfig:
    """The effective config: preset (or defaults), then the file's values, then ``--set`` overrides.

    Args:
        preset: ``cpu`` / ``paper`` or None for ``MapperConfig()``.
        config_file: Optional partial config file.
        overrides: ``"section.key=value"`` strings.

    Returns:
        The validated config.

    Raises:
        ValueError: An unknown key or an invalid value (the message names the key).
    """
    base = MapperConfig.preset(preset) if preset else MapperConfig()
    tree = copy.deepcopy(base.to_dict())
    if config_file is not None:
        _merge(tree, read_config_file(config_file), f"config {config_file}:")
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"--set {item}: expected key=value (e.g. field.optim.iters_per_frame=2)")
        key, value = item.split("=", 1)
        _set(tree, key.strip(), parse_value(value), "--set")
    try:
        return MapperConfig.from_dict(tree)
    except TypeError as exc:
        raise ValueError(f"config: {exc}") from exc
