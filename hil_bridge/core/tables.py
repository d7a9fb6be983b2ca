"""Typed building of frozen dataclasses from TOML tables.

Field constraints live in each dataclass field's metadata: ``min``, ``min_exclusive``, ``max``,
``choices``. Every problem is one :class:`ConfigError` naming the file, the dotted key and what is
expected.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from hil_bridge.core.errors import ConfigError

_FLOAT_MAX_INT = int(sys.float_info.max)
"""An integer above this has no float (``float(10**400)`` overflows)."""


def describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        item = describe(args[0]).removeprefix("an ").removeprefix("a ")
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {item}s"
        return f"a list of {len(args)} {item}s"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def coerce(value: Any, tp: Any, key: str, src: str, base: Any = None) -> Any:
    def bad(expected: str | None = None) -> ConfigError:
        shown = repr(value)
        shown = shown if len(shown) <= 60 else f"{shown[:40]}... ({len(shown)} characters)"
        return ConfigError(src, key, f"expected {expected or describe(tp)}, got {shown}")

    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        if isinstance(value, int) and abs(value) > _FLOAT_MAX_INT:
            raise bad("a finite number")
        if not math.isfinite(value):
            raise bad("a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad()
        return value
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise bad()
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not variadic and len(value) != len(args):
            raise bad()
        kinds = [args[0]] * len(value) if variadic else list(args)
        return tuple(coerce(v, t, f"{key}[{i}]", src) for i, (v, t) in enumerate(zip(value, kinds)))
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise bad("a table")
        return build(tp, value, key, src, base=base)
    raise TypeError(f"unsupported config field type {tp!r} at {key}")  # a programming error


def check(value: Any, meta: Mapping[str, Any], key: str, src: str) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(src, key, f"expected one of {', '.join(map(str, meta['choices']))}, got {value!r}")
    for v in value if isinstance(value, tuple) else (value,):
        if "min" in meta and v < meta["min"]:
            raise ConfigError(src, key, f"expected a value >= {meta['min']}, got {v!r}")
        if "min_exclusive" in meta and v <= meta["min_exclusive"]:
            raise ConfigError(src, key, f"expected a value > {meta['min_exclusive']}, got {v!r}")
        if "max" in meta and v > meta["max"]:
            raise ConfigError(src, key, f"expected a value <= {meta['max']}, got {v!r}")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved field types of a table's dataclass (resolving them costs about a millisecond
    a class, and a tuner builds a config per particle)."""
    return typing.get_type_hints(cls)


def build(cls: type, table: Mapping[str, Any], prefix: str, src: str, base: Any = None) -> Any:
    """An instance of dataclass ``cls`` from ``table``; unknown keys and bad values refused.

    Keys the table leaves out keep their value in ``base`` (the field's default instance for a
    nested table), else the class default: ``[controller.params.x] kp = 3`` changes only kp.
    """
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in ("parts",)}
    hints = _hints(cls)
    for key in table:
        if key not in fields:
            allowed = ", ".join(sorted(fields)) or "no keys"
            raise ConfigError(src, f"{prefix}.{key}", f"unknown key (expected one of: {allowed})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}"
        if name not in table:
            if base is not None:
                kwargs[name] = getattr(base, name)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(src, key, f"missing value: expected {describe(hints[name])}")
            continue
        nested_base = getattr(base, name) if base is not None else (
            f.default if f.default is not dataclasses.MISSING else None)
        value = coerce(table[name], hints[name], key, src, base=nested_base)
        check(value, f.metadata, key, src)
        kwargs[name] = value
    return cls(**kwargs)


def build_parts(plugin: type, table: Mapping[str, Any], prefix: str, src: str,
                 common: Iterable[str]) -> dict[str, Any]:
    parts: dict[str, Any] = {}
    types_ = plugin.config_types(table)  # type: ignore[attr-defined]
    for key in table:
        if key not in types_ and key not in common:
            allowed = ", ".join(sorted([*common, *types_]))
            raise ConfigError(src, f"{prefix}.{key}", f"unknown key (expected one of: {allowed})")
    for name, tp in types_.items():
        sub = table.get(name, {})
        key = f"{prefix}.{name}"
        if not isinstance(sub, dict):
            raise ConfigError(src, key, f"expected a table, got {sub!r}")
        if isinstance(tp, Mapping):  # a table chosen by its kind
            kind = sub.get("kind")
            if not isinstance(kind, str) or kind not in tp:
                raise ConfigError(src, f"{key}.kind", f"expected one of {', '.join(tp)}, got {kind!r}")
            tp = tp[kind]
        parts[name] = build(tp, sub, key, src)
    return parts


def plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    return value
