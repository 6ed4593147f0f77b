"""Typed, validated loading of plain mappings (parsed YAML or stored JSON) into dataclasses.

One mechanism serves the protocol file, the model configuration stored with each head and
every config section, so every path reports errors the same way: the source (file), the key
path (``training.phase1.epochs``) and the bad value. Unknown keys are errors, never ignored.

Constraints live in field metadata: ``min``, ``max`` (inclusive) and ``choices``; ``limit``, a
sanity upper bound that ``TEM_CONTINUAL_NO_LIMITS=1`` lifts (a size a user may really want, but
that is far more likely a typo than a plan); for lists ``min_items``, ``max_items`` and, for
each item, ``item_min`` and ``item_limit``. Errors quote at most a short excerpt of a bad value,
however large it is.
"""

from __future__ import annotations

import dataclasses
import math
import os
import reprlib
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from tem_continual.errors import ProtocolError

T = TypeVar("T")

#: A JSON object as parsed or about to be dumped, free-form by design (stored provenance and
#: metrics, architectures, a protocol's plain form). Structured results are dataclasses
#: (evaluation/records.py); this names the documents whose keys belong to their writer.
JsonObject = dict[str, Any]

_MISSING = object()

#: Set to 1 to lift the sanity limits (``limit`` metadata); hard bounds (``max``) stay.
NO_LIMITS_VAR = "TEM_CONTINUAL_NO_LIMITS"
_EXCERPT_CHARS = 80
_repr = reprlib.Repr()
_repr.maxlevel = 3
_repr.maxstring = 40
_repr.maxother = 40
_repr.maxlist = _repr.maxtuple = _repr.maxdict = _repr.maxset = 5


def excerpt(value: Any, limit: int = _EXCERPT_CHARS) -> str:
    """A short repr of ``value`` for an error message: never the whole of a huge value."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = _repr.repr(value)
    except (RecursionError, ValueError):
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(source: str, path: str, message: str) -> ProtocolError:
    where = f"{source}: " if source else ""
    key = path or "<top level>"
    return ProtocolError(f"{where}{key}: {message}")


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "null"
    if dataclasses.is_dataclass(tp):
        return "mapping"
    if origin in (list, tuple):
        return "list"
    if origin is dict:
        return "mapping"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, source: str, path: str, meta: Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _convert(value, options[0], source, path, meta)
        for arg in options:
            try:
                return _convert(value, arg, source, path, meta)
            except ProtocolError:
                continue
        raise _fail(source, path, f"expected {_type_name(tp)}, got {excerpt(value)}")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices or isinstance(value, bool) != any(
            isinstance(c, bool) for c in choices if c == value
        ):
            raise _fail(source, path, f"expected one of {list(choices)}, got {excerpt(value)}")
        return value
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, source=source, path=path)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise _fail(source, path, f"expected a list, got {excerpt(value)}")
        args = get_args(tp)
        item_tp = args[0] if args else Any
        bounds = {"min": meta.get("min_items"), "max": meta.get("max_items")}
        _check_bounds(len(value), source, path, bounds, what="length")
        item_meta = {"min": meta.get("item_min"), "limit": meta.get("item_limit")}
        items = [
            _convert(v, item_tp, source, f"{path}[{i}]", item_meta) for i, v in enumerate(value)
        ]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise _fail(source, path, f"expected a mapping, got {excerpt(value)}")
        key_tp, val_tp = get_args(tp) or (Any, Any)
        out = {}
        for k, v in value.items():
            kk = _convert(k, key_tp, source, f"{path}.<key {excerpt(k)}>", {})
            out[kk] = _convert(v, val_tp, source, f"{path}.{excerpt(k, 40)}", {})
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(source, path, f"expected true or false, got {excerpt(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(source, path, f"expected an integer, got {excerpt(value)}")
        _check_bounds(value, source, path, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(source, path, f"expected a number, got {excerpt(value)}")
        try:
            value = float(value)
        except OverflowError:  # an integer too large for a float
            raise _fail(source, path, f"expected a finite number, got {excerpt(value)}") from None
        if not math.isfinite(value):
            raise _fail(source, path, f"expected a finite number, got {excerpt(value)}")
        _check_bounds(value, source, path, meta)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _fail(source, path, f"expected a string, got {excerpt(value)}")
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise _fail(source, path, f"expected one of {list(choices)}, got {excerpt(value)}")
        return value
    raise TypeError(f"typed: unsupported field type {tp!r} at {path}")


def _check_bounds(
    value: float, source: str, path: str, meta: Mapping[str, Any], what: str = ""
) -> None:
    lo, hi, limit = meta.get("min"), meta.get("max"), meta.get("limit")
    label = f"{what} " if what else ""
    if lo is not None and value < lo:
        raise _fail(source, path, f"{label}must be at least {lo}, got {excerpt(value)}")
    if hi is not None and value > hi:
        raise _fail(source, path, f"{label}must be at most {hi}, got {excerpt(value)}")
    if limit is not None and value > limit and os.environ.get(NO_LIMITS_VAR) != "1":
        raise _fail(
            source,
            path,
            f"{label}{excerpt(value)} is above the sanity limit {limit} "
            f"(set {NO_LIMITS_VAR}=1 to lift it if you mean it)",
        )


def from_mapping(cls: type[T], data: Any, source: str = "", path: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys and wrongly typed values."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise _fail(source, path, f"expected a mapping, got {excerpt(data)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = unknown[0]
        # a key is printed as it is only when it is plain text: a newline in it would forge
        # a second line of the one-line error
        bad = key if isinstance(key, str) and key.isprintable() else excerpt(key, 40)
        bad = bad if len(bad) <= 60 else bad[:57] + "..."
        prefix = f"{path}." if path else ""
        raise _fail(
            source,
            f"{prefix}{bad}",
            f"unknown key (known keys here: {', '.join(sorted(fields))})",
        )
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], source, sub, dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _fail(source, sub, "required key is missing")
    try:
        obj = cls(**kwargs)
    except ProtocolError as exc:  # a check in __post_init__ names its key: "<key>: <why>"
        key, sep, why = str(exc).partition(": ")
        if sep and key in fields:
            raise _fail(source, f"{path}.{key}" if path else key, why) from None
        raise _fail(source, path, str(exc)) from None
    return obj


def to_mapping(obj: Any) -> Any:
    """The plain-JSON form of a config dataclass (lists, not tuples), inverse of from_mapping."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


def field(default: Any = _MISSING, **meta: Any) -> Any:
    """A dataclass field with validation metadata (``min``, ``max``, ``choices``, ``help``)."""
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (list, dict)):
        return dataclasses.field(
            default_factory=lambda d=default: typing.cast(Any, _copy(d)), metadata=meta
        )
    return dataclasses.field(default=default, metadata=meta)


def _copy(value: Any) -> Any:
    if isinstance(value, list):
        return [_copy(v) for v in value]
    if isinstance(value, dict):
        return {k: _copy(v) for k, v in value.items()}
    return value


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key path, type, default, help) for every field of ``cls``, nested sections expanded.

    ``docs/protocols.md`` is checked against this list, so the documented keys stay true.
    """
    rows: list[tuple[str, str, str, str]] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if f.default is not dataclasses.MISSING:
            default: Any = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = _MISSING
        if dataclasses.is_dataclass(tp):
            rows.append((path, "mapping", "", str(f.metadata.get("help", ""))))
            rows.extend(describe(tp, f"{path}."))
            continue
        optional = _optional_dataclass(tp)
        if optional is not None:
            rows.append((path, "mapping or null", _show(default), str(f.metadata.get("help", ""))))
            rows.extend(describe(optional, f"{path}."))
            continue
        item = _dataclass_item(tp)
        if item is not None:
            shown = "required" if default is _MISSING else _show(to_mapping(default))
            rows.append((path, "list of mappings", shown, str(f.metadata.get("help", ""))))
            rows.extend(describe(item, f"{path}[]."))
            continue
        shown = "required" if default is _MISSING else _show(to_mapping(default))
        rows.append((path, _type_name(tp), shown, str(f.metadata.get("help", ""))))
    return rows


def _show(value: Any) -> str:
    import json

    return json.dumps(value)


def _optional_dataclass(tp: Any) -> Any:
    """The dataclass X of ``X | None``, else None."""
    if get_origin(tp) in (Union, types.UnionType):
        inner = [a for a in get_args(tp) if a is not type(None)]
        if len(inner) == 1 and dataclasses.is_dataclass(inner[0]):
            return inner[0]
    return None


def _dataclass_item(tp: Any) -> Any:
    """The dataclass inside list[X] or list[X] | None, else None."""
    if get_origin(tp) in (Union, types.UnionType):
        inner = [a for a in get_args(tp) if a is not type(None)]
        return _dataclass_item(inner[0]) if len(inner) == 1 else None
    if get_origin(tp) in (list, tuple):
        args = get_args(tp)
        if args and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None
