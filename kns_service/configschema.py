"""Declarative, validated configuration: frozen dataclasses built from TOML tables.

A field is declared with :func:`param` (default, range, unit, choices). :func:`build`
turns a parsed TOML table into the dataclass, rejecting unknown keys, wrong types and
out-of-range values with a :class:`ConfigError` that names the key path and the expected
form.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A configuration value that does not fit its declaration."""


def param(default=dataclasses.MISSING, *, min=None, max=None, unit: str = "",
          choices=None, doc: str = "", default_factory=dataclasses.MISSING):
    """A dataclass field with its range, unit and allowed values."""
    meta = {"min": min, "max": max, "unit": unit, "choices": choices, "doc": doc}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _form(tp, meta) -> str:
    """Human-readable expected form of a field."""
    unit = f" {meta.get('unit')}" if meta.get("unit") else ""
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("min"), meta.get("max")
    rng = ""
    if lo is not None or hi is not None:
        rng = f" in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
    name = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))
    return f"{name}{rng}{unit}"


def _convert(tp, value, meta, path):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, meta, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{path}': expected a table [{path}], got {value!r}")
        return build(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{path}': expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, meta, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"config key '{path}': expected a list of {len(args)} values, "
                              f"got {len(value)}")
        return tuple(_convert(a, v, meta, f"{path}[{i}]") for i, (a, v) in
                     enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"config key '{path}': expected {_form(tp, meta)}, got {value!r}")
        value = float(value)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{path}': expected {_form(tp, meta)}, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{path}': expected true or false, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{path}': expected {_form(tp, meta)}, got {value!r}")
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"config key '{path}': expected {_form(tp, meta)}, got {value!r}")
    lo, hi = meta.get("min"), meta.get("max")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and (
            (lo is not None and value < lo) or (hi is not None and value > hi)):
        raise ConfigError(f"config key '{path}': expected {_form(tp, meta)}, got {value!r}")
    return value


def build(cls, data: dict, path: str = ""):
    """Instance of dataclass ``cls`` from a TOML table; errors name ``path.key``."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(f"config key '{key}': unknown key; expected one of "
                          + ", ".join(sorted(fields)))
    kwargs = {}
    for name, f in fields.items():
        key = f"{path}.{name}" if path else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"config key '{key}': missing; expected "
                                  f"{_form(hints[name], f.metadata)}")
            continue
        kwargs[name] = _convert(hints[name], data[name], f.metadata, key)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"config table '{path or '<root>'}': {exc}") from exc


def load_toml(path) -> dict:
    """Parsed TOML file; a syntax error becomes a ConfigError naming the file."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: TOML syntax error: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from exc


def shipped_or_path(name_or_path, directory, what: str) -> Path:
    """The TOML file of a shipped name (``directory/NAME.toml``) or the given path; an
    unknown name is a ConfigError listing the known ones."""
    p = Path(name_or_path)
    if p.suffix:
        return p
    p = Path(directory) / f"{name_or_path}.toml"
    if not p.exists():
        known = ", ".join(sorted(q.stem for q in Path(directory).glob("*.toml")))
        raise ConfigError(f"unknown {what} {str(name_or_path)!r}; known: {known}")
    return p
