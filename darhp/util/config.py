"""Config tables -> frozen dataclasses: the one TOML-mapping loader every package uses.

``from_mapping(cls, table)`` builds a frozen dataclass tree from a parsed TOML table
(``tomllib``): unknown keys are an error naming the key and listing the known ones, missing
keys take their defaults, lists become tuples, ints are accepted for floats, and every type
mismatch names the full dotted key. Range checks belong to each dataclass's
``__post_init__``; this module knows nothing of what the keys mean.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar


class ConfigError(ValueError):
    """A configuration table has an unknown key or a value of the wrong type or range."""


T = TypeVar("T")


def from_mapping(cls: type[T], data: Mapping[str, Any], *, where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a (TOML) mapping, recursively.

    Unknown keys raise ``ConfigError`` naming the key; missing keys take defaults; lists
    become tuples; ints are accepted for float fields. A field whose metadata names
    ``derived_from`` (the key it is set from by an enclosing table) is not a key: setting it
    raises ``ConfigError`` naming the key to set instead.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    derived = {
        f.name: f.metadata["derived_from"]
        for f in dataclasses.fields(cls)
        if "derived_from" in f.metadata
    }
    for name in sorted(set(data) & set(derived)):
        raise ConfigError(
            f"[{where or cls.__name__}] {name} is set from {derived[name]}: set that instead"
        )
    names = {f.name for f in dataclasses.fields(cls) if f.init} - set(derived)
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown key(s) {unknown} in [{where or cls.__name__}]; known: {sorted(names)}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:  # a dataclass's own range check (e.g. an InputError): name the table
        raise ConfigError(f"[{where or cls.__name__}] {exc}") from exc


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, where)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"[{where}] must be a table")
        return from_mapping(tp, value, where=where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        targs = typing.get_args(tp)
        inner = targs[0] if targs else Any
        return tuple(_coerce(inner, v, where) for v in value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value
