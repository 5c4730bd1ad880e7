"""YAML -> frozen dataclass loading with strict validation.

Every config in the project is one frozen dataclass; `from_mapping` checks that the mapping has
no unknown keys, that every value has the field's type, and that declared ranges hold. Errors
name the file and the dotted key, e.g. ``config/vehicles/x.yaml: key 'tau_delta': must be > 0``.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or mapping is malformed; the message names the file and key."""


def field_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                hi_open: bool = False, **kw: Any) -> Any:
    """A dataclass field with a numeric range checked by `from_mapping`."""
    md = dict(kw.pop("metadata", {}) or {})
    md["range"] = (lo, hi, lo_open, hi_open)
    return dataclasses.field(metadata=md, **kw)


def _check_range(name: str, value: Any, rng: tuple) -> None:
    lo, hi, lo_open, hi_open = rng
    if isinstance(value, (tuple, list)):
        for v in value:
            _check_range(name, v, rng)
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    if not math.isfinite(value):
        raise ConfigError(f"key '{name}': must be finite, got {value!r}")
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ConfigError(f"key '{name}': must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise ConfigError(f"key '{name}': must be {'<' if hi_open else '<='} {hi}, got {value!r}")


def _coerce(name: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(name, a, value)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"key '{name}': invalid value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"key '{name}': must be one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"key '{name}': expected a mapping, got {type(value).__name__}")
        return from_mapping(tp, value, prefix=f"{name}.")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"key '{name}': expected a list, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"key '{name}': expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
        item_t = args[0] if args else Any
        return tuple(_coerce(f"{name}[{i}]", item_t, v) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"key '{name}': expected a mapping")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"key '{name}': expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"key '{name}': expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"key '{name}': expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"key '{name}': expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, prefix: str = "") -> T:
    """Build dataclass `cls` from `data`; unknown keys, bad types and out-of-range values raise."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping at '{prefix.rstrip('.') or '<top>'}', "
                          f"got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(f"unknown key '{prefix}{unknown[0]}' (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        full = f"{prefix}{name}"
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing required key '{full}'")
            continue
        value = _coerce(full, hints[name], data[name])
        if "range" in f.metadata:
            _check_range(full, value, f.metadata["range"])
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{prefix or ''}{e}") from None
    return obj


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file; a syntax error becomes a ConfigError naming the file and line."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1} column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}:{where}: invalid YAML: {getattr(e, 'problem', e)}") from None


def load_dataclass(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """Load `cls` from a YAML file (optionally from one top-level `section`)."""
    data = load_yaml(path)
    if section is not None:
        if not isinstance(data, Mapping) or section not in data:
            raise ConfigError(f"{path}: missing top-level key '{section}'")
        data = data[section]
    try:
        return from_mapping(cls, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "config"


def resolve_named(kind: str, name_or_path: str | Path) -> Path:
    """`dcsc_rover` -> config/<kind>/dcsc_rover.yaml; a path is returned as is if it exists."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists() or "/" in str(name_or_path):
        if not p.exists():
            raise ConfigError(f"{p}: no such file")
        return p
    cand = CONFIG_DIR / kind / f"{name_or_path}.yaml"
    if not cand.exists():
        avail = sorted(x.stem for x in (CONFIG_DIR / kind).glob("*.yaml"))
        raise ConfigError(f"unknown {kind[:-1] if kind.endswith('s') else kind} '{name_or_path}' "
                          f"(available: {', '.join(avail)}; or give a path to a YAML file)")
    return cand
