"""The ``--attack KIND[:key=value,...]`` option. Injection itself is issue 7; the syntax is reserved here."""

from __future__ import annotations

from lidar_fg.errors import ConfigError


def _value(v: str) -> int | float | bool | str:
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return v


def parse_attack_spec(spec: str) -> dict:
    """``"tree:start=10,end=50"`` -> ``{"kind": "tree", "start": 10, "end": 50}`` (numbers parsed)."""
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"empty attack spec {spec!r}; expected KIND[:key=value,...]")
    kind, _, rest = spec.strip().partition(":")
    kind = kind.strip()
    if not kind.isidentifier():
        raise ConfigError(f"attack spec {spec!r}: bad kind {kind!r}; expected KIND[:key=value,...]")
    out: dict = {"kind": kind}
    if rest.strip():
        for item in rest.split(","):
            key, eq, val = item.partition("=")
            key = key.strip()
            if not eq or not key.isidentifier() or not val.strip():
                raise ConfigError(f"attack spec {spec!r}: bad item {item!r}; expected key=value")
            if key in out:
                raise ConfigError(f"attack spec {spec!r}: key {key!r} given twice")
            out[key] = _value(val.strip())
    return out
