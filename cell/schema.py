"""Validate plain YAML data against frozen dataclasses, with one-line, fixable error messages.

Rules a dataclass field can carry in `metadata`: `min`, `max` (inclusive bounds, applied to a number or
to each element of a sequence), `gt` / `lt` (exclusive bounds), `choices` (allowed values), `length`
(exact sequence length). Nested dataclasses, `tuple[T, ...]`, fixed tuples, `list[Dataclass]`,
`Optional`, `Literal` and plain scalars are supported.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

from cell.errors import ConfigError

__all__ = ["closest", "from_data", "to_data"]


def closest(name: str, choices: typing.Iterable[str]) -> str:
    """' (did you mean X?)' or '' when nothing is close."""
    match = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _fail(where: str, key: str, expected: str, found: Any) -> typing.NoReturn:
    raise ConfigError(f"{where}: {key}: expected {expected}, found {found!r}")


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (tuple, list):
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} values"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if tp is type(None):
        return "null"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _check_bounds(where: str, key: str, value: Any, meta: typing.Mapping[str, Any]) -> None:
    if "choices" in meta and value not in meta["choices"]:
        _fail(where, key, "one of " + ", ".join(repr(c) for c in meta["choices"]), value)
    if "length" in meta and isinstance(value, tuple) and len(value) != meta["length"]:
        _fail(where, key, f"a list of {meta['length']} values", list(value))
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        if "min" in meta and v < meta["min"]:
            _fail(where, key, f"a value >= {meta['min']}", value)
        if "max" in meta and v > meta["max"]:
            _fail(where, key, f"a value <= {meta['max']}", value)
        if "gt" in meta and v <= meta["gt"]:
            _fail(where, key, f"a value > {meta['gt']}", value)
        if "lt" in meta and v >= meta["lt"]:
            _fail(where, key, f"a value < {meta['lt']}", value)


def _convert(where: str, key: str, tp: Any, value: Any) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(where, key, a, value)
            except ConfigError as e:
                errors.append(e)
        _fail(where, key, _type_name(tp), value)
    if origin is Literal:
        if value not in get_args(tp):
            _fail(where, key, _type_name(tp), value)
        return value
    if dataclasses.is_dataclass(tp):
        return from_data(tp, value, where, key)
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            _fail(where, key, _type_name(tp), value)
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_convert(where, f"{key}[{i}]", args[0], v) for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                _fail(where, key, _type_name(tp), list(value))
            items = [_convert(where, f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True))]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            _fail(where, key, "a mapping", value)
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(where, key, "true or false", value)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(where, key, "an integer", value)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(where, key, "a number", value)
        if value != value:
            _fail(where, key, "a number", value)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            _fail(where, key, "a string", value)
        return value
    raise TypeError(f"unsupported config field type {tp!r} at {key}")


def from_data(cls: type, data: Any, where: str, prefix: str = "") -> Any:
    """Build dataclass `cls` from mapping `data`; `where` names the file for messages."""
    label = prefix or "(top level)"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        _fail(where, label, "a mapping", data)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in data:
        if k not in fields:
            key = f"{prefix}.{k}" if prefix else str(k)
            raise ConfigError(f"{where}: {key}: unknown key{closest(str(k), fields)}; valid keys: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: {key}: required key is missing (expected {_type_name(hints[name])})")
            continue
        value = _convert(where, key, hints[name], data[name])
        _check_bounds(where, key, value, f.metadata)
        kwargs[name] = value
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ConfigError as e:
            raise ConfigError(f"{where}: {prefix + ': ' if prefix else ''}{e}") from None
    return obj


def to_data(obj: Any) -> Any:
    """A dataclass tree back to plain YAML-able data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_data(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple | list):
        return [to_data(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_data(v) for k, v in obj.items()}
    return obj
