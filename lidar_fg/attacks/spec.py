"""Attack specs: the ``KIND[:key=value,...]`` syntax, the parameters of every kind and their validation.

Nothing here reads a dataset (:func:`check_attacks` works before one exists); :mod:`lidar_fg.attacks.apply`
checks the rest against the dataset. See ``docs/attacks.md`` for the kinds and parameters.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from lidar_fg.errors import ConfigError

ATTACK_KINDS = ("tree", "fake_object", "removal", "replay", "delay", "freeze", "drift", "relocate")

#: object boxes of ``fake_object`` (length, width, height; m)
OBJECT_SIZES = {"pedestrian": (0.5, 0.5, 1.7), "car": (4.5, 1.8, 1.5)}


# ------------------------------------------------------------------------------------------------ spec syntax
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


# ------------------------------------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class Param:
    """One attack parameter: default (None = unset / derived), type, bounds, help text."""

    default: object
    type: str  # "int" | "float" | "str" | "choice" | "actor"
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    help: str = ""


_RANGE = {
    "start": Param(None, "int", 0, None, help="first attacked target frame (default N//3; 0 if end <= N//3)"),
    "end": Param(None, "int", 1, None,
                 help="one past the last attacked target frame (default 2N//3; N if start >= 2N//3)"),
}
_GROUND = Param(1.6, "float", 0.0, 1000.0, help="fallback ground height below the sensor when no points are near (m)")
_FRAME = Param("world", "choice", choices=("world", "sensor"),
               help="world: x/y/z in the world (needs the target pose); sensor: treat the sensor frame as the world "
                    "(a fixed target without a known pose)")

PARAMETERS: dict[str, dict[str, Param]] = {
    "tree": {
        "points": Param(4096, "int", 1, 1_000_000, help="points of the generated cloud"),
        "height": Param(5.0, "float", 0.5, 100.0, help="total height (m)"),
        "distance": Param(15.0, "float", 0.0, 10_000.0, help="horizontal distance from the sensor at frame start (m)"),
        "bearing": Param(0.0, "float", -360.0, 360.0, help="deg from the sensor's +x (projected), counter-clockwise"),
        "x": Param(None, "float", help="explicit world x (with y) instead of distance/bearing"),
        "y": Param(None, "float", help="explicit world y (with x)"),
        "frame": _FRAME,
        "sensor_height": _GROUND,
    },
    "fake_object": {
        "object": Param("pedestrian", "choice", choices=tuple(OBJECT_SIZES), help="box of the spoofed object"),
        "points": Param(60, "int", 20, 200, help="at most this many rays are spoofed per frame"),
        "distance": Param(10.0, "float", 0.0, 1000.0, help="horizontal distance from the sensor (m)"),
        "bearing": Param(0.0, "float", -360.0, 360.0, help="deg from the sensor's +x, counter-clockwise"),
        "yaw": Param(0.0, "float", -360.0, 360.0, help="object heading relative to the bearing (deg)"),
        "range_noise": Param(0.02, "float", 0.0, 1.0, help="sigma of the spoofed ranges (m)"),
        "sensor_height": _GROUND,
    },
    "removal": {
        "actor": Param("auto", "actor", help="actor id of truth/labels (simulated data), or auto"),
        "x": Param(None, "float", help="sphere centre (with y, z) instead of an actor"),
        "y": Param(None, "float"),
        "z": Param(None, "float"),
        "radius": Param(1.0, "float", 0.01, 1000.0, help="sphere radius (m)"),
        "frame": _FRAME,
    },
    "replay": {
        "lag": Param(5.0, "float", 0.0, 1e6, help="age of the replayed content (s)"),
        "renoise": Param(0.02, "float", 0.0, 1.0, help="sigma of the range re-jitter (m)"),
    },
    "delay": {
        "delay": Param(0.2, "float", 0.0, 1e6, help="age of the delayed content (s)"),
        "renoise": Param(0.02, "float", 0.0, 1.0, help="sigma of the range re-jitter (m)"),
    },
    "freeze": {},
    "drift": {
        "mode": Param("points", "choice", choices=("points", "stamps"), help="shift the points or the stamps"),
        "rate": Param(None, "float", -1e3, 1e3,
                      help="per frame: m (points, default 0.01) or s (stamps, default 0.002)"),
        "bearing": Param(90.0, "float", -360.0, 360.0,
                         help="points mode: shift direction in the sensor xy plane (deg)"),
    },
    "relocate": {
        "source": Param(None, "str", help="another dataset folder: its target frames, in order, cycled"),
        "yaw": Param(90.0, "float", -360.0, 360.0, help="default mode: rotation about the sensor z axis (deg)"),
        "shift": Param(20.0, "float", -1e5, 1e5, help="default mode: then a shift along the sensor x axis (m)"),
    },
}
_DRIFT_RATE = {"points": 0.01, "stamps": 0.002}


def _spec_text(d: Mapping) -> str:
    items = ",".join(f"{k}={v}" for k, v in d.items() if k != "kind")
    return f"{d.get('kind')}" + (f":{items}" if items else "")


@dataclass
class AttackSpec:
    """A validated attack: ``kind``, every parameter of the kind (defaults filled; start/end None until the
    frame count is known), the text it came from and the keys the user gave."""

    kind: str
    params: dict
    text: str
    given: frozenset

    @classmethod
    def parse(cls, spec: str | Mapping | AttackSpec) -> AttackSpec:
        """From ``"KIND[:k=v,...]"`` or a dict with ``kind``; unknown kinds/keys and bad values raise
        :class:`ConfigError` naming the spec, the key and the problem."""
        if isinstance(spec, AttackSpec):
            return spec
        if isinstance(spec, Mapping):
            d, text = dict(spec), _spec_text(spec)
            if "kind" not in d:
                raise ConfigError(f"attack spec {text!r}: missing 'kind'")
        else:
            d, text = parse_attack_spec(spec), str(spec).strip()
        kind = d.pop("kind")
        if kind not in ATTACK_KINDS:
            raise ConfigError(f"attack spec {text!r}: unknown kind {kind!r} (known: {', '.join(ATTACK_KINDS)})")
        schema = {**_RANGE, **PARAMETERS[kind]}
        params = {}
        for key, val in d.items():
            if key not in schema:
                raise ConfigError(f"attack spec {text!r}: unknown key {key!r} for {kind} "
                                  f"(known: {', '.join(schema)})")
            params[key] = _coerce(text, key, val, schema[key])
        given = frozenset(params)
        full = {k: params.get(k, p.default) for k, p in schema.items()}
        out = cls(kind, full, text, given)
        out._check_keys()
        return out

    def error(self, problem: str, key: str | None = None) -> ConfigError:
        return ConfigError(f"attack spec {self.text!r}: " + (f"key {key!r}: " if key else "") + problem)

    def _check_keys(self) -> None:
        p, g = self.params, self.given
        if self.kind == "tree":
            if ("x" in g) != ("y" in g):
                raise self.error("give both x and y (world position) or neither", "x" if "x" not in g else "y")
            if "x" in g and ({"distance", "bearing"} & g):
                raise self.error("give either x,y or distance,bearing, not both", "distance")
        elif self.kind == "fake_object":
            L, W, _ = OBJECT_SIZES[p["object"]]
            if p["distance"] <= 0.5 * np.hypot(L, W) + 0.1:
                raise self.error(f"{p['distance']} m puts the sensor inside the {p['object']} box", "distance")
        elif self.kind == "removal":
            xyz = {"x", "y", "z"} & g
            if xyz and xyz != {"x", "y", "z"}:
                raise self.error("give all of x, y, z (sphere centre) or none", sorted({"x", "y", "z"} - xyz)[0])
            if xyz and "actor" in g:
                raise self.error("give either an actor or x,y,z, not both", "actor")
            if not xyz and ({"radius", "frame"} & g):
                raise self.error("only applies to a removal at x,y,z", sorted({"radius", "frame"} & g)[0])
        elif self.kind == "drift":
            if p["rate"] is None:
                p["rate"] = _DRIFT_RATE[p["mode"]]
            if p["rate"] == 0:
                raise self.error("must not be 0", "rate")
            if p["mode"] == "stamps" and "bearing" in g:
                raise self.error("only applies to mode=points", "bearing")
        elif self.kind == "relocate" and p["source"] is not None and ({"yaw", "shift"} & g):
            raise self.error("yaw/shift apply to the default mode, not with source", sorted({"yaw", "shift"} & g)[0])
        if self.kind in ("replay", "delay"):
            key = "lag" if self.kind == "replay" else "delay"
            if not p[key] > 0:
                raise self.error("must be > 0", key)

    def frame_range(self, n: int) -> tuple[int, int]:
        """Resolved ``(start, end)`` for a target of ``n`` frames; raises when outside the recording."""
        start, end = self.params["start"], self.params["end"]
        if start is None:  # N//3, or 0 when only an early end is given
            start = n // 3 if end is None or end > n // 3 else 0
        if end is None:  # 2N//3, or N when only a late start is given
            end = (2 * n) // 3 if start < (2 * n) // 3 else n
        if start >= n:
            raise self.error(f"start={start} is outside the recording ({n} target frames)", "start")
        if end > n:
            raise self.error(f"end={end} is outside the recording ({n} target frames)", "end")
        if end <= start:
            raise self.error(f"empty frame range start={start}, end={end} ({n} target frames)", "end")
        if self.kind == "freeze" and end - start < 2:
            raise self.error("freeze needs end - start >= 2 (frame start is the one repeated)", "end")
        return int(start), int(end)

    def to_dict(self) -> dict:
        return {"kind": self.kind, **self.params}


def _coerce(text: str, key: str, val: object, p: Param) -> object:
    def bad(problem: str) -> ConfigError:
        return ConfigError(f"attack spec {text!r}: key {key!r}: {problem}")

    if isinstance(val, str) and p.type in ("int", "float", "actor"):
        val = _value(val.strip())  # dict specs (e.g. from JSON) may carry numbers as text
    if p.type == "actor":
        if val == "auto":
            return val
        if isinstance(val, bool) or not isinstance(val, int | np.integer) or int(val) <= 0:
            raise bad(f"expected 'auto' or a positive actor id, got {val!r}")
        return int(val)
    if p.type == "choice":
        if val not in p.choices:
            raise bad(f"expected one of {', '.join(p.choices)}, got {val!r}")
        return val
    if p.type == "str":
        return str(val)
    if isinstance(val, bool) or not isinstance(val, int | float | np.integer | np.floating):
        raise bad(f"expected {'an integer' if p.type == 'int' else 'a number'}, got {val!r}")
    if p.type == "int":
        if float(val) != int(val):
            raise bad(f"expected an integer, got {val!r}")
        val = int(val)
    else:
        val = float(val)
        if not np.isfinite(val):
            raise bad(f"expected a finite number, got {val!r}")
    if p.lo is not None and val < p.lo:
        raise bad(f"{val} is below the minimum {p.lo:g}")
    if p.hi is not None and val > p.hi:
        raise bad(f"{val} is above the maximum {p.hi:g}")
    return val


def check_attacks(attacks: Iterable[str | Mapping], frames: int | None = None) -> list[AttackSpec]:
    """Parse and validate specs without a dataset (kinds, keys, values; the frame range when ``frames``
    is given). :func:`apply_attacks` checks the rest against the dataset before writing anything."""
    specs = [AttackSpec.parse(a) for a in attacks]
    if frames is not None:
        for s in specs:
            s.frame_range(int(frames))
    return specs
