"""Plain data <-> frozen dataclasses, generically: the one-line config error, dotted-path views
(`flatten`, `nest`, `merge`) and `build`, which makes a nested dataclass from TOML-like data and refuses
unknown keys (with the closest match) and wrong or non-finite values. `oprl_cli.config` defines the
run's dataclasses on top of this; nothing here knows them."""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import typing
from typing import Any


class ConfigError(ValueError):
    """Bad user input; the CLI prints the message on one line and exits with code 2."""

    def __init__(self, message: str, path: str | None = None):
        super().__init__(message)
        self.path = path
        """The dotted setting the message is about, when it is about one."""


def require(ok: bool, path: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{path}: {message}", path)


def plain(value: Any) -> Any:
    """The value as JSON gives it back (tuples become lists), to compare with the baseline file."""
    return json.loads(json.dumps(value))


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{path}."))
        else:
            out[path] = value
    return out


def field_paths(cls: type, prefix: str = "") -> list[str]:
    paths = []
    for f in dataclasses.fields(cls):
        hint = typing.get_type_hints(cls)[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            paths.extend(field_paths(hint, f"{prefix}{f.name}."))
        else:
            paths.append(f"{prefix}{f.name}")
    return paths


def unknown_key(path: str, allowed: list[str], source: str) -> ConfigError:
    close = difflib.get_close_matches(path, allowed, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"{source}unknown key {path!r}{hint}")


def _coerce(value: Any, hint: Any, path: str, source: str) -> Any:
    """Check one value against a field's type; ints are accepted for floats, nothing else is cast."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}{path}: expected a list, got {value!r}")
        return tuple(_coerce(v, item, f"{path}[{i}]", source) for i, v in enumerate(value))
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        if not math.isfinite(value):  # TOML's inf/nan, or `--delta 1e400` (a float overflowing to inf)
            raise ConfigError(f"{source}{path}: must be a finite number, got {value!r}")
        return float(value)
    if hint is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if hint in (str, bool) and type(value) is hint:
        return value
    raise ConfigError(f"{source}{path}: expected {getattr(hint, '__name__', hint)}, got {value!r}")


def build(cls: type, data: dict[str, Any], prefix: str = "", source: str = "", root: type | None = None) -> Any:
    """Build a (nested) frozen dataclass from plain data, rejecting unknown keys (the closest of `root`'s
    dotted field paths suggested; `root` defaults to `cls`) and wrong types."""
    root = root or cls
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if key not in names:
            raise unknown_key(path, field_paths(root), source)
        hint = hints[key]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}{path}: expected a table, got {value!r}")
            kwargs[key] = build(hint, value, f"{path}.", source, root)
        else:
            kwargs[key] = _coerce(value, hint, path, source)
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a dataclass that checks itself (envs.doom.scenario.Scenario)
        raise ConfigError(f"{source}{prefix.rstrip('.') or cls.__name__}: {exc}") from None


def nest(overrides: dict[str, Any]) -> dict[str, Any]:
    """`{"a.b": 1}` -> `{"a": {"b": 1}}`, merging paths that share a prefix."""
    out: dict[str, Any] = {}
    for path, value in overrides.items():
        node = out
        *parents, leaf = path.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{path}: {p!r} is a value, not a table")
        node[leaf] = value
    return out


def merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out
