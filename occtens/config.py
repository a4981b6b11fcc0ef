"""Typed, validated configs: dataclasses <-> JSON/YAML, with dotted command-line overrides.

Each component owns one ``@dataclass`` config (``TokenizerConfig``, ``TrainConfig``, ...) with a
``validate()`` method that raises ``ValueError`` naming the bad field. This module gives them:

- :func:`to_dict` / :func:`from_dict`: exact round trip; unknown keys and wrong types are refused
  (a config saved beside weights must mean exactly one model);
- :func:`apply_overrides`: ``["model.width=64", "scales=[1,2,4]"]`` (values parsed as YAML), the
  layer that the CLI's ``--set`` and ``--config FILE.yaml`` sit on;
- :func:`save_config` / :func:`load_config`: ``config.json`` written atomically.

No registries, no string ``type=`` dispatch, no inheritance chains: presets are plain functions in
:mod:`occtens.presets` that return these dataclasses.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from occtens.io import atomic_write_json, read_json

__all__ = ["to_dict", "from_dict", "apply_overrides", "load_yaml_overrides", "save_config", "load_config", "ConfigError"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value or file that does not fit its dataclass."""


def to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass (nested allowed) -> plain JSON-able dict; tuples become lists."""
    if not dataclasses.is_dataclass(cfg):
        raise TypeError(f"to_dict expects a dataclass instance, got {type(cfg).__name__}")
    return _plain(dataclasses.asdict(cfg))


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Coerce ``value`` to the annotated type ``tp``, or raise ConfigError naming ``where``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:  # X | None: X's own error says what is wrong (an unknown key, a type)
            return _convert(options[0], value, where)
        for a in options:
            try:
                return _convert(a, value, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: {value!r} fits none of {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return _from_dict(tp, value, where)
    if origin in (tuple, list):
        return _convert_sequence(origin, args, value, where)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_convert(kt, k, where): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    return _convert_scalar(tp, value, where)


def _convert_sequence(origin: type, args: tuple[Any, ...], value: Any, where: str) -> tuple | list:
    """A list or tuple field: a fixed-length tuple item by item, else every item as the one item type."""
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: expected a list, got {value!r}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        out = [_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
    else:
        a = args[0] if args else Any
        out = [_convert(a, v, f"{where}[{i}]") for i, v in enumerate(value)]
    return tuple(out) if origin is tuple else out


def _convert_scalar(tp: Any, value: Any, where: str) -> Any:
    """bool, int (an integral float reads as one; a bool does not), float, str, or an instance of ``tp``."""
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: cannot read {value!r} as {tp}")


def _from_dict(cls: type[T], d: dict[str, Any], where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} for {cls.__name__}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in d.items():
        kwargs[name] = _convert(hints[name], value, f"{where}.{name}" if where else name)
    try:
        obj = cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ValueError as e:
            raise ConfigError(f"{where or cls.__name__}: {e}") from None
    return obj


def from_dict(cls: type[T], d: dict[str, Any]) -> T:
    """Build and validate ``cls`` from a dict; refuses unknown keys and wrong types."""
    return _from_dict(cls, d, "")


def _open_sections(cls: type, d: dict[str, Any], key: str) -> None:
    """Fill the optional sections on ``key``'s path that are None (a field ``X | None`` with X a
    dataclass, e.g. ``world.ego_priors`` of the ``paper`` preset) with X's defaults, so that a
    dotted override can set one field of such a section."""
    tp: Any = cls
    for p in key.split(".")[:-1]:
        if not dataclasses.is_dataclass(tp) or not isinstance(d, dict) or p not in d:
            return
        hint = typing.get_type_hints(tp).get(p)
        inner = [a for a in typing.get_args(hint) if dataclasses.is_dataclass(a)]
        if d[p] is None and len(inner) == 1:
            d[p] = to_dict(inner[0]())
        tp, d = (inner[0] if inner else hint), d[p]


def _set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    cur = d
    for p in parts[:-1]:
        if p not in cur or not isinstance(cur[p], dict):
            raise ConfigError(f"override {key!r}: {p!r} is not a section of the config")
        cur = cur[p]
    if parts[-1] not in cur:
        raise ConfigError(f"override {key!r}: unknown key {parts[-1]!r}; known: {sorted(cur)}")
    cur[parts[-1]] = value


def apply_overrides(cfg: T, overrides: list[str] | dict[str, Any] | None) -> T:
    """Return a new validated config with dotted overrides applied.

    ``overrides`` is ``["a.b=1", "c=[1,2]"]`` (values parsed as YAML) or a nested/dotted dict.
    """
    if not overrides:
        return cfg
    d = to_dict(cfg)
    if isinstance(overrides, dict):
        items = list(_flatten(overrides).items())
    else:
        items = []
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r} must look like key=value")
            k, v = item.split("=", 1)
            items.append((k.strip(), yaml.safe_load(v)))
    for k, v in items:
        _open_sections(type(cfg), d, k)
        _set_dotted(d, k, v)
    return from_dict(type(cfg), d)


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def load_yaml_overrides(path: str | Path) -> dict[str, Any]:
    """Read a YAML file of (nested or dotted) overrides."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot read config overrides: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of overrides, got {type(data).__name__}")
    return data


def save_config(cfg: Any, path: str | Path, kind: str | None = None) -> Path:
    """Write ``{"kind": ..., "config": ...}`` atomically; ``kind`` defaults to the class name."""
    return atomic_write_json(path, {"kind": kind or type(cfg).__name__, "config": to_dict(cfg)})


def load_config(cls: type[T], path: str | Path, kind: str | None = None) -> T:
    """Read a config written by :func:`save_config`, refusing another kind or a bad field."""
    path = Path(path)
    data = read_json(path, "JSON config", ConfigError, missing_msg="config file not found")
    want = kind or cls.__name__
    if not isinstance(data, dict) or "config" not in data:
        raise ConfigError(f"{path}: not an occtens config file (no 'config' key)")
    if data.get("kind") != want:
        raise ConfigError(f"{path}: holds a {data.get('kind')!r} config, expected {want!r}")
    try:
        return from_dict(cls, data["config"])
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
