"""Declarative, validated configuration: frozen dataclasses built from TOML tables.

A field is declared with :func:`param` (default, range, unit, choices). :func:`build`
turns a parsed TOML table into the dataclass, rejecting unknown keys, wrong types and
out-of-range values with a :class:`ConfigError` that names the key path and the expected
form.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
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


def read_toml(path) -> tuple[str, dict]:
    """The text of a TOML file and its parsed table; a file that cannot be read, is not
    UTF-8 text or not TOML is a ConfigError naming the file once."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset "
                          f"{exc.start}); expected a TOML file") from None
    return text, parse_toml(text, str(p))


def parse_toml(text: str, source: str) -> dict:
    """Parsed TOML text; a syntax error is a ConfigError naming ``source``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: TOML syntax error: {exc}") from None


def load_toml(path) -> dict:
    """Parsed TOML file (see :func:`read_toml` for its errors)."""
    return read_toml(path)[1]


def build_file(cls, path, data: dict | None = None):
    """Instance of dataclass ``cls`` from a TOML file (its parsed table ``data`` when
    already read); any error names the file once."""
    data = load_toml(path) if data is None else data
    try:
        return build(cls, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def merge_tables(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in: tables recursively, any other value of ``over``
    replacing that of ``base``. Neither input is changed."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_tables(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


SHIPPED_PACKAGE = "kns_config"     # the source tree's config/ folder (pyproject.toml)


def shipped_dir(kind: str = "") -> Path:
    """The folder of the shipped TOML files: the example daemon configurations (``kind``
    ""), ``"scenarios"`` or ``"imu_profiles"``. They are package data, so this works from
    any working directory, in an editable install as in a wheel."""
    return Path(importlib.resources.files(SHIPPED_PACKAGE).joinpath(kind))


def shipped_names(kind: str = "") -> list[str]:
    """The names of the shipped TOML files of ``kind`` (see :func:`shipped_dir`)."""
    return sorted(p.stem for p in shipped_dir(kind).glob("*.toml"))


def shipped_or_path(name_or_path, kind: str, what: str) -> Path:
    """The TOML file of a shipped name of ``kind`` (``paper-gnss``; see
    :func:`shipped_dir`), or the given file path (anything with a suffix or a directory
    part, returned as is); an unknown name is a ConfigError listing the known ones."""
    text = str(name_or_path)
    if Path(text).suffix or "/" in text:
        return Path(text)
    p = shipped_dir(kind) / f"{text}.toml"
    if not p.is_file():
        raise ConfigError(f"unknown {what} {text!r}; expected one of "
                          f"{', '.join(shipped_names(kind))} or a TOML file")
    return p
