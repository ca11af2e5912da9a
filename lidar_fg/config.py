"""Config objects: dataclasses with defaults that dump to and load from JSON, saved with every run.

Subclass :class:`Config` with ``@dataclass``; nested configs are dataclass fields of Config type.
Unknown keys on load are an error (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Self

from lidar_fg.errors import ConfigError


@dataclasses.dataclass
class Config:
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, Config) else list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Self:
        d = dict(d or {})
        hints = typing.get_type_hints(cls)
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
                kwargs[name] = tuple(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> Self:
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{path}: cannot load config ({e})") from None


def _config_type(typ: Any) -> type[Config] | None:
    if isinstance(typ, type) and issubclass(typ, Config):
        return typ
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        for a in typing.get_args(typ):
            if isinstance(a, type) and issubclass(a, Config):
                return a
    return None
