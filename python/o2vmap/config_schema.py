"""Typed settings: every settings dataclass checks the type and range of each value when it is built.

A settings dataclass derives from :class:`Checked`; its fields' type hints say what each value may be and
``Annotated`` metadata its range, e.g.::

    @dataclass
    class OptimConfig(Checked):
        iters_per_frame: PositiveInt = 8
        \"\"\"Adam steps per mapped frame.\"\"\"

Understood hints: ``int``, ``float`` (finite; an int is taken as a float), ``bool``, ``str``, ``Literal[...]``,
``tuple[X, ...]`` and ``tuple[X, Y]`` (a list is taken as a tuple), ``X | None``, nested settings dataclasses (a
mapping, or an instance of a base class, is built into one), and ``Annotated[X, constraint, ...]`` with the constraints of this module
(:class:`Range`, :class:`Pattern`, :class:`PowerOfTwo`, :class:`MinLength`). ``Any`` and other hints are not
checked.

A bad value raises :class:`ConfigError` (a ``ValueError``) naming the dotted key, the value and what is
expected: ``field.optim.iters_per_frame: expected an integer >= 1, got -1``. :func:`build` makes a settings
dataclass from plain data (a JSON / TOML / YAML tree) and names unknown keys; :func:`validate` re-checks a
whole tree after it was changed in place.

This module imports nothing of o2vmap (every layer may use it).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

__all__ = [
    "Byte",
    "Checked",
    "ConfigError",
    "Cosine",
    "Device",
    "MinLength",
    "NonNegativeFloat",
    "NonNegativeInt",
    "Pattern",
    "PositiveFloat",
    "PositiveInt",
    "PowerOfTwo",
    "Range",
    "Share",
    "build",
    "describe",
    "field_hint",
    "validate",
]


class ConfigError(ValueError):
    """A setting has a wrong type, is out of range, or is not a known key.

    Attributes:
        key: The dotted key (``"field.optim.iters_per_frame"``; ``""`` for the whole config).
        detail: What is wrong (``"expected an integer >= 1, got -1"``).
    """

    def __init__(self, key: str, detail: str) -> None:
        self.key = key
        self.detail = detail
        super().__init__(f"{key}: {detail}" if key else detail)

    def within(self, prefix: str) -> ConfigError:
        """The same error with its key below ``prefix`` (``"field"`` + ``"optim.x"`` -> ``"field.optim.x"``)."""
        if not prefix:
            return self
        return ConfigError(_join(prefix, self.key), self.detail)


# ---------------------------------------------------------------------------------------------------- constraints


@dataclass(frozen=True)
class Range:
    """Bounds of a number: ``ge`` / ``gt`` (lower, inclusive / exclusive), ``le`` / ``lt`` (upper)."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def holds(self, value: Any) -> bool:
        """Whether ``value`` lies within the bounds."""
        return (
            (self.ge is None or value >= self.ge)
            and (self.gt is None or value > self.gt)
            and (self.le is None or value <= self.le)
            and (self.lt is None or value < self.lt)
        )

    def describe(self) -> str:
        """``"> 0"``, ``">= 1"``, ``"in [0, 1]"``, ``"in (0.001, 100]"``, ..."""
        low = self.ge if self.ge is not None else self.gt
        high = self.le if self.le is not None else self.lt
        if low is not None and high is not None:
            left = "[" if self.ge is not None else "("
            right = "]" if self.le is not None else ")"
            return f"in {left}{_num(low)}, {_num(high)}{right}"
        if low is not None:
            return f"{'>=' if self.ge is not None else '>'} {_num(low)}"
        if high is not None:
            return f"{'<=' if self.le is not None else '<'} {_num(high)}"
        return ""


@dataclass(frozen=True)
class Pattern:
    """A text that matches ``regex`` as a whole; ``description`` (used in messages) says it in words."""

    regex: str
    description: str

    def holds(self, value: Any) -> bool:
        """Whether ``value`` matches."""
        return re.fullmatch(self.regex, value) is not None

    def describe(self) -> str:
        """The description."""
        return self.description


@dataclass(frozen=True)
class PowerOfTwo:
    """A positive power of two (1, 2, 4, ...)."""

    def holds(self, value: Any) -> bool:
        """Whether ``value`` is a positive power of two."""
        return value > 0 and value & (value - 1) == 0

    def describe(self) -> str:
        """``"a power of two"``."""
        return "that is a power of two"


@dataclass(frozen=True)
class MinLength:
    """A sequence or text of at least ``length`` items."""

    length: int

    def holds(self, value: Any) -> bool:
        """Whether ``value`` has at least ``length`` items."""
        return len(value) >= self.length

    def describe(self) -> str:
        """``"with at least N items"``."""
        return "that is not empty" if self.length == 1 else f"with at least {self.length} items"


PositiveInt = Annotated[int, Range(ge=1)]
"""An integer >= 1."""
NonNegativeInt = Annotated[int, Range(ge=0)]
"""An integer >= 0."""
PositiveFloat = Annotated[float, Range(gt=0)]
"""A finite number > 0."""
NonNegativeFloat = Annotated[float, Range(ge=0)]
"""A finite number >= 0."""
Share = Annotated[float, Range(ge=0, le=1)]
"""A number in [0, 1]."""
Cosine = Annotated[float, Range(ge=-1, le=1)]
"""A cosine, in [-1, 1]."""
Byte = Annotated[int, Range(ge=0, le=255)]
"""An integer in [0, 255]."""
Device = Annotated[
    str, Pattern(r"cpu|cuda(:\d+)?|mps|xpu(:\d+)?", "a torch device name (cpu, cuda, cuda:N, mps, xpu, xpu:N)")
]
"""A torch device name."""


class Checked:
    """Base of settings dataclasses: ``__post_init__`` checks every field (see the module docstring).

    A subclass may add checks that involve several fields by overriding :meth:`cross_checks`.
    """

    def __post_init__(self) -> None:
        """Check every field's type and range (ConfigError naming the field)."""
        validate(self)

    def cross_checks(self) -> Iterable[tuple[str, str]]:
        """Problems that involve several fields, as ``(key, what is wrong)`` pairs; none by default."""
        return ()


# ---------------------------------------------------------------------------------------------------- checking


def validate(settings: Any, prefix: str = "") -> None:
    """Check (and normalise: int -> float, list -> tuple) every field of a settings dataclass and those below it.

    Args:
        settings: A dataclass instance (e.g. a ``MapperConfig`` changed in place after it was built).
        prefix: Dotted key of ``settings`` in the error messages.

    Raises:
        ConfigError: The first bad value, named by its dotted key.
    """
    if not dataclasses.is_dataclass(settings) or isinstance(settings, type):
        raise ConfigError(prefix, f"expected a settings dataclass, got {type(settings).__name__}")
    hints = _hints(type(settings))
    for f in dataclasses.fields(settings):
        key = _join(prefix, f.name)
        value = getattr(settings, f.name)
        clean = _check(hints.get(f.name, Any), value, key)
        if clean is not value:
            object.__setattr__(settings, f.name, clean)
    cross = getattr(settings, "cross_checks", None)
    if callable(cross):
        for key, detail in cross():
            raise ConfigError(_join(prefix, key), detail)


def build(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """A settings dataclass from plain data (nested mappings for nested settings), checked.

    Keys that are not fields raise; missing keys keep the field's default. A class may rewrite an older form of
    its data first with a classmethod ``upgrade_dict(data) -> data``.

    Args:
        cls: The settings dataclass.
        data: Field name -> value (nested settings as mappings or instances).
        prefix: Dotted key of this section in the error messages.

    Returns:
        The instance.

    Raises:
        ConfigError: An unknown key or a bad value, named by its dotted key.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, f"expected a section (a mapping of keys to values), got {_show(data)}")
    upgrade = getattr(cls, "upgrade_dict", None)
    if callable(upgrade):
        try:
            data = upgrade(dict(data))
        except ConfigError as exc:
            raise exc.within(prefix) from None
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            section = prefix or "the config"
            raise ConfigError(_join(prefix, str(key)), f"unknown key (known in {section}: {', '.join(names)})")
        kwargs[key] = _check(hints.get(key, Any), value, _join(prefix, key))
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise exc.within(prefix) from None


def field_hint(cls: type, dotted: str) -> Any:
    """The type hint of the setting at ``dotted`` below the settings dataclass ``cls``.

    Raises:
        ConfigError: A part of the key is not a field (the message names the known keys).
    """
    hint: Any = cls
    parts = dotted.split(".")
    for depth, name in enumerate(parts):
        where = ".".join(parts[:depth])
        section = _dataclass_of(hint)
        if section is None:
            raise ConfigError(".".join(parts[: depth + 1]), f"{where} is a value, not a section")
        names = [f.name for f in dataclasses.fields(section)]
        if name not in names:
            raise ConfigError(
                ".".join(parts[: depth + 1]), f"unknown key (known in {where or 'the config'}: {', '.join(names)})"
            )
        hint = _hints(section)[name]
    return hint


def describe(hint: Any) -> str:
    """What a type hint accepts, in words (``"an integer >= 1"``, ``"one of 'a', 'b'"``, ...)."""
    base, constraints = _split_annotated(hint)
    text = _describe_base(base)
    for c in constraints:
        more = c.describe()
        if isinstance(c, Pattern):
            text = more  # the pattern's words say what the text is
        elif more:
            text = f"{text} {more}"
    return text


# ---------------------------------------------------------------------------------------------------- internals


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _join(prefix: str, key: str) -> str:
    if not prefix:
        return key
    if not key:
        return prefix
    return f"{prefix}{key}" if key.startswith("[") else f"{prefix}.{key}"


def _num(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _split_annotated(hint: Any) -> tuple[Any, tuple[Any, ...]]:
    if typing.get_origin(hint) is Annotated:
        args = typing.get_args(hint)
        base, constraints = _split_annotated(args[0])
        return base, constraints + tuple(c for c in args[1:] if hasattr(c, "holds"))
    return hint, ()


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (Union, types.UnionType)


def _dataclass_of(hint: Any) -> type | None:
    base, _ = _split_annotated(hint)
    if isinstance(base, type) and dataclasses.is_dataclass(base):
        return base
    return None


def _describe_base(hint: Any) -> str:
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a text"
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if _is_union(hint):
        args = typing.get_args(hint)
        parts = [describe(a) for a in args if a is not type(None)]
        if type(None) in args:
            parts.append("null")
        return " or ".join(parts)
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({describe(args[0])})"
        return f"a list of {len(args)} values ({', '.join(describe(a) for a in args)})"
    if _dataclass_of(hint) is not None:
        return f"a section ({hint.__name__})"
    return getattr(hint, "__name__", str(hint))


def _check(hint: Any, value: Any, key: str) -> Any:
    """``value`` as the hint wants it (normalised), or ConfigError naming ``key``."""
    base, constraints = _split_annotated(hint)
    clean = _check_base(base, value, key, hint)
    for c in constraints:
        if not c.holds(clean):
            raise ConfigError(key, f"expected {describe(hint)}, got {_show(value)}")
    return clean


def _check_base(base: Any, value: Any, key: str, hint: Any) -> Any:  # noqa: C901 (one branch per kind)
    def bad() -> ConfigError:
        return ConfigError(key, f"expected {describe(hint)}, got {_show(value)}")

    if base is Any or base is object:
        return value
    if _is_union(base):
        args = typing.get_args(base)
        if value is None:
            if type(None) in args:
                return None
            raise bad()
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check(arg, value, key)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1 and errors[0].key != key:
            raise errors[0]  # deeper inside the one choice (an element or a nested key): name that
        raise bad()
    if base is bool:
        if isinstance(value, bool):
            return value
        raise bad()
    if base is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise bad()
        return int(value)
    if base is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise bad()
        number = float(value)
        if not math.isfinite(number):
            raise ConfigError(key, f"expected {describe(hint)} (finite), got {_show(value)}")
        return value if type(value) is float else number
    if base is str:
        if isinstance(value, str):
            return value
        raise bad()
    if typing.get_origin(base) is Literal:
        for option in typing.get_args(base):
            if type(value) is type(option) and value == option:
                return value
        raise bad()
    if typing.get_origin(base) is tuple:
        if not isinstance(value, (tuple, list)):
            raise bad()
        args = typing.get_args(base)
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_check(args[0], v, f"{key}[{i}]") for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                raise bad()
            items = [_check(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
        out = tuple(items)
        return value if isinstance(value, tuple) and all(a is b for a, b in zip(out, value, strict=True)) else out
    section = _dataclass_of(base)
    if section is not None:
        if isinstance(value, section):
            validate(value, key)
            return value
        if dataclasses.is_dataclass(value) and not isinstance(value, type) and issubclass(section, type(value)):
            # an instance of a base class (e.g. a FieldConfig where a MapperFieldConfig goes): the subclass built
            # from its fields, and from same-named attributes set on it for the fields the subclass adds
            data = {f.name: getattr(value, f.name) for f in dataclasses.fields(section) if hasattr(value, f.name)}
            return build(section, data, key)
        if isinstance(value, Mapping):
            return build(section, value, key)
        raise bad()
    origin = typing.get_origin(base)
    if origin is dict:
        if not isinstance(value, Mapping):
            raise bad()
        return value
    return value
