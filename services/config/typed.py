"""Building nested frozen dataclasses from YAML-ish dicts, with errors that name the key.

Used by `services.config` for presets, ``--config FILE`` and ``-o key=value`` overrides:
every unknown key and every wrongly typed value is rejected before any work starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any

import yaml

from services.runtime.errors import UsageError

# Keys that an older groove read, and what replaced them (a clear error, not "unknown").
RENAMED = {
    "levels.max_walls": "'levels.wall_cells': the number of wall cells drawn over the padded "
    "max_size x max_size grid (the public code's rule; e.g. 15 over 10x10)",
}


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def coerce(value: Any, tp, key: str):
    """``value`` as type ``tp`` or a UsageError naming ``key``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise UsageError(f"config key {key!r} must be a mapping")
        return build(tp, value, prefix=key + ".")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, key)
            except UsageError:
                pass
        raise UsageError(f"config key {key!r}: {value!r} is not one of {', '.join(map(_type_name, args))}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"config key {key!r} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise UsageError(f"config key {key!r} must have {len(args)} entries, got {len(value)}")
        return tuple(coerce(v, a, key) for v, a in zip(value, args))
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise UsageError(f"config key {key!r} must be one of {', '.join(map(str, choices))}, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise UsageError(f"config key {key!r} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UsageError(f"config key {key!r} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"config key {key!r} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise UsageError(f"config key {key!r} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config field type {tp!r} at {key}")


def build(cls, data: dict, prefix: str = ""):
    """An instance of dataclass ``cls`` from ``data``; missing keys take their defaults."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    refuse_unknown(data, fields, prefix)
    kwargs = {name: coerce(data[name], hints[name], prefix + name) for name in data}
    return cls(**kwargs)


def refuse_unknown(data: dict, fields, prefix: str = "") -> None:
    """A UsageError for the first key of ``data`` not among ``fields`` (names), with the
    key it was renamed to or the nearest names."""
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = prefix + unknown[0]
        if key in RENAMED:
            raise UsageError(f"config key {key!r} was replaced by {RENAMED[key]}")
        raise UsageError(f"unknown config key {key!r}{_did_you_mean(unknown[0], fields, prefix)}")


def _did_you_mean(name: str, fields, prefix: str) -> str:
    """``"; did you mean 'prefix.close'?"`` for the nearest field names, or ``""``."""
    close = difflib.get_close_matches(name, list(fields), n=2, cutoff=0.6)
    if not close:
        return ""
    return "; did you mean " + " or ".join(repr(prefix + c) for c in close) + "?"


def describe(cls, default, current, prefix: str = "") -> list[tuple[str, str, Any, Any]]:
    """``(dotted key, type, default, current)`` for every leaf field of the dataclass
    ``cls``, where ``default`` and ``current`` are instances of it."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, d, c = hints[f.name], getattr(default, f.name), getattr(current, f.name)
        if dataclasses.is_dataclass(tp):
            rows += describe(tp, d, c, prefix + f.name + ".")
        else:
            rows.append((prefix + f.name, _type_text(tp), d, c))
    return rows


def _type_text(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else _type_text(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        inner = f"{_type_text(args[0])}, ..." if len(args) == 2 and args[1] is Ellipsis else ", ".join(map(_type_text, args))
        return f"[{inner}]"
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    return _type_name(tp)


def to_dict_value(v):
    """A leaf value as plain JSON (tuples as lists)."""
    return [to_dict_value(x) for x in v] if isinstance(v, tuple) else v


def to_dict(obj) -> dict:
    """Plain nested dict of a config (tuples as lists), for YAML, JSON and MLflow."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    return plain(obj)


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


def apply_override(data: dict, override: str) -> dict:
    """Apply one ``dotted.key=value`` (value parsed as YAML) to a nested dict, in place."""
    if "=" not in override:
        raise UsageError(f"override {override!r} must look like key=value")
    key, raw = override.split("=", 1)
    key = key.strip()
    if not key:
        raise UsageError(f"override {override!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        raise UsageError(f"override {override!r}: value is not valid YAML") from None
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise UsageError(f"config key {key!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value
    return data


def merge(base: dict, update: dict) -> dict:
    """Deep merge of ``update`` into a copy of ``base``."""
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def choice(value: Any, allowed, key: str):
    """``value`` when it is one of ``allowed``; else a UsageError naming the key, the list and
    the nearest (``unifrom`` → did you mean 'uniform'?)."""
    if value in allowed:
        return value
    import difflib

    near = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1, cutoff=0.6)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    raise UsageError(f"config key {key!r} must be one of {', '.join(map(str, allowed))}, got {value!r}{hint}")

