"""Config objects: dataclasses with defaults that dump to and load from JSON, saved with every run.

Subclass :class:`Config` with ``@dataclass``; nested configs are dataclass fields of Config type.
Unknown keys on load are an error (a typo must not silently fall back to a default), and every value is
checked against its field's type and, for string options, against the class's :attr:`Config.choices` when
the config is built, so a bad config fails with :class:`~lidar_fg.errors.ConfigError` (CLI exit code 3)
before any work starts. A subclass with its own ``__post_init__`` calls ``super().__post_init__()``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

from lidar_fg.errors import ConfigError
from lidar_fg.files import write_text_atomic


@dataclasses.dataclass
class Config:
    #: the allowed values of string fields (and of the elements of ``tuple[str, ...]`` fields), by field name
    choices: ClassVar[Mapping[str, tuple[str, ...]]] = {}

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the field when a value has the wrong type or is not an option."""
        hints = _field_types(type(self))
        name = type(self).__name__
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not _is_instance(v, hints[f.name]):
                raise ConfigError(f"{name}.{f.name} must be {_type_text(hints[f.name])}, got {v!r}")
        for field_name, options in self.choices.items():
            v = getattr(self, field_name)
            for item in v if isinstance(v, tuple) else (v,):
                if item not in options:
                    raise ConfigError(f"{name}.{field_name}: unknown option {item!r}; options: {', '.join(options)}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, Config) else list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Self:
        d = dict(d or {})
        hints = _field_types(cls)
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown key(s) {unknown}; known: {sorted(known)}")
        kwargs: dict[str, Any] = {}
        for name, value in d.items():
            typ = hints[name]
            sub = _config_type(typ)
            if sub is not None and isinstance(value, dict):
                kwargs[name] = sub.from_dict(value)
            elif typing.get_origin(typ) is tuple and isinstance(value, list):
                kwargs[name] = _as_tuples(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)

    def with_overrides(self, assignments: list[str] | tuple[str, ...]) -> Self:
        """A copy with ``KEY=VALUE`` assignments applied: dotted keys reach nested configs
        (``target.model=vlp16``), values are JSON (``[-100, 100]``, ``true``, ``0.05``) or else plain text."""
        d = self.to_dict()
        for a in assignments:
            key, sep, text = a.partition("=")
            if not sep or not key.strip():
                raise ConfigError(f"expected KEY=VALUE, got {a!r}")
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
            *path, last = key.strip().split(".")
            node = d
            for part in path:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"{key}: {part!r} is not a nested config")
            node[last] = value
        return type(self).from_dict(d)

    def save(self, path: str | Path) -> Path:
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Self:
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{path}: cannot load config ({e})") from None
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None


def _config_type(typ: Any) -> type[Config] | None:
    if isinstance(typ, type) and issubclass(typ, Config):
        return typ
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        for a in typing.get_args(typ):
            if isinstance(a, type) and issubclass(a, Config):
                return a
    return None


@cache
def _field_types(cls: type) -> dict[str, Any]:
    """The resolved annotations of a config class (resolving them costs ~0.1 ms; configs are built often)."""
    return typing.get_type_hints(cls)


def _as_tuples(value: object) -> object:
    """JSON lists (nested too) as tuples, as tuple-typed fields hold them."""
    return tuple(_as_tuples(v) for v in value) if isinstance(value, list | tuple) else value


def _is_instance(v: object, typ: Any) -> bool:
    """``v`` fits the field annotation ``typ`` (bool, int, float, str, Config, ``X | None``, tuples)."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        return any(_is_instance(v, a) for a in typing.get_args(typ))
    if typ is type(None):
        return v is None
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(v, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_is_instance(x, args[0]) for x in v)
        return len(v) == len(args) and all(_is_instance(x, a) for x, a in zip(v, args, strict=True))
    if typ is float:
        return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)
    if typ is int:
        return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)
    if typ is bool:
        return isinstance(v, bool | np.bool_)
    if isinstance(typ, type):
        return isinstance(v, typ)
    return True  # an annotation this checker does not know: accepted


def _type_text(typ: Any) -> str:
    if isinstance(typ, type) and typing.get_origin(typ) is None:
        return "a number" if typ is float else "an integer" if typ is int else typ.__name__
    return str(typ).replace("typing.", "")
