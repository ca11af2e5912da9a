"""Attack injectors: spoof the (first) target scanner of any dataset folder, simulated or real.

>>> from lidar_fg.sim.attacks import apply_attacks, attack_dataset
>>> attack_dataset("data/rooftop", "data/rooftop_tree", ["tree:start=20,end=40"], seed=0)   # doctest: +SKIP

Every attack touches target frames ``start <= k < end`` (0-based index in stamp order; defaults
``N//3`` and ``2N//3``) and never the reference. Attacks are applied in the order given, each to the
dataset as the previous ones left it, deterministically from ``seed``. Ground truth goes to
``truth/attack_frames.csv``, ``truth/attacks.json``, ``truth/attack_labels/<target>/<stamp_ns>.npz`` and
the ``attack`` column of ``truth/frames.csv``. See ``docs/attacks.md`` for the kinds and parameters.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidar_fg.errors import ConfigError, InputError
from lidar_fg.geometry import T_from_xyz_quat, heading, invert, make_T, rot_z, transform_points, unit_sphere
from lidar_fg.io.dataset import ATTACK_FRAME_COLUMNS, Dataset, load_dataset
from lidar_fg.io.frames import read_frame, write_frame
from lidar_fg.io.tables import json_default
from lidar_fg.types import Frame

log = logging.getLogger(__name__)

ATTACK_KINDS = ("tree", "fake_object", "removal", "replay", "delay", "freeze", "drift", "relocate")

#: actor label written for injected points when truth/labels/<target>/<stamp>.npz is rewritten
ATTACK_LABEL = -1
#: object boxes of ``fake_object`` (length, width, height; m)
OBJECT_SIZES = {"pedestrian": (0.5, 0.5, 1.7), "car": (4.5, 1.8, 1.5)}
#: actor kinds ``removal: actor=auto`` prefers: moving people first (the reference sees them as moving
#: objects), then people standing or sitting still
MOVING_PEDESTRIANS = ("pedestrian", "runner", "jumper")
PEDESTRIAN_LIKE = (*MOVING_PEDESTRIANS, "standing", "sitting")
TREE_GROUND_RADIUS = 2.0  # m: points within this horizontal distance give the tree's ground height
OBJECT_GROUND_RADIUS = 1.5  # m: same for fake objects (per frame, in the level sensor frame)
GROUND_PERCENTILE = 10.0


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


# ------------------------------------------------------------------------------------------------ dataset state
def _atomic(path: Path, write: Callable[[Path], object]) -> None:
    """Write through a temporary file in the same folder and rename it over ``path`` (never writes into a
    hard-linked file, see :func:`attack_dataset`). The temporary name starts with '.', which dataset
    readers skip, and keeps the extension, which frame writers use to pick the format."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _save_npz(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic(path, lambda p: np.savez_compressed(p, **arrays))


def _write_csv(path: Path, header: list[str], rows: Iterable[list]) -> None:
    from lidar_fg.io.tables import format_value

    def w(p: Path) -> None:
        with p.open("w", newline="") as fh:
            cw = csv.writer(fh, lineterminator="\n")
            cw.writerow(header)
            for r in rows:
                cw.writerow([v if isinstance(v, str) else format_value(v) for v in r])

    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic(path, w)


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(x.strip() for x in r)]
    if not rows:
        raise InputError("empty CSV file (no header)", path)
    return [h.strip() for h in rows[0]], rows[1:]


@dataclass
class _FrameTruth:
    """Attack truth of one target frame: per-point injected mask and removed points (sensor frame)."""

    injected: np.ndarray
    removed: np.ndarray
    touched: bool = False


class _Ctx:
    """The (first) target of a dataset folder, its stamps/files, truth tables and poses; all writes go here."""

    def __init__(self, root: Path, ds: Dataset | None = None):
        self.root = Path(root)
        self.ds = ds if ds is not None else load_dataset(self.root)
        rec = self.ds.target
        self.name = rec.name
        self.info = rec.info
        self.frames_dir = self.root / rec.name / "frames"
        self.stamps_ns: list[int] = [int(s) for s in rec.stamps_ns]
        self.exts = [Path(n).suffix for n in rec.names]
        self.N = len(self.stamps_ns)
        if self.N == 0:
            raise InputError("the target has no frames", self.frames_dir)
        d = np.diff(self.stamps_ns) * 1e-9
        self.period = float(np.median(d)) if len(d) else 1.0 / self.info.rate_hz
        self.truth_dir = self.root / "truth"
        self.labels_dir = self.truth_dir / "labels" / self.name
        self.alabels_dir = self.truth_dir / "attack_labels" / self.name
        refs = self.ds.references
        self.ref_name = refs[0].name if refs else None
        self.ref_stamps_ns = [int(s) for s in refs[0].stamps_ns] if refs else []
        # truth/frames.csv (kept as text: untouched cells stay byte-identical)
        self.fcsv_path = self.truth_dir / "frames.csv"
        self.fcsv: tuple[list[str], list[list[str]]] | None = None
        self.t_true: np.ndarray | None = None
        self.poses: np.ndarray | None = None
        self.pose_source = None
        if self.fcsv_path.is_file():
            header, rows = _read_csv(self.fcsv_path)
            if len(rows) != self.N:
                raise InputError(f"{len(rows)} rows for {self.N} target frames", self.fcsv_path)
            self.fcsv = (header, rows)
            col = {c: i for i, c in enumerate(header)}
            try:
                if "t_true" in col:
                    self.t_true = np.array([float(r[col["t_true"]]) for r in rows])
                if all(c in col for c in ("x", "y", "z", "qx", "qy", "qz", "qw")):
                    xyz = np.array([[float(r[col[c]]) for c in ("x", "y", "z")] for r in rows])
                    q = np.array([[float(r[col[c]]) for c in ("qx", "qy", "qz", "qw")] for r in rows])
                    self.poses = T_from_xyz_quat(xyz, q).reshape(-1, 4, 4)
                    self.pose_source = "truth/frames.csv"
            except ValueError as e:
                raise InputError(f"unparsable number ({e})", self.fcsv_path) from None
        if self.poses is None and self.info.T_world_sensor is not None:
            self.poses = np.tile(self.info.T_world_sensor, (self.N, 1, 1))
            self.pose_source = f"{self.name}/scanner.json T_world_sensor (fixed)"
        # truth/attack_frames.csv
        self.af_path = self.truth_dir / "attack_frames.csv"
        self.kinds: list[list[str]] = [[] for _ in range(self.N)]
        self.n_injected = np.zeros(self.N, np.int64)
        self.n_removed = np.zeros(self.N, np.int64)
        self.time_shift = np.zeros(self.N)
        if self.af_path.is_file():
            header, rows = _read_csv(self.af_path)
            col = {c: i for i, c in enumerate(header)}
            if len(rows) != self.N or any(c not in col for c in ATTACK_FRAME_COLUMNS):
                raise InputError(f"expected columns {ATTACK_FRAME_COLUMNS} and {self.N} rows", self.af_path)
            for k, r in enumerate(rows):
                a = r[col["attack"]].strip()
                self.kinds[k] = [] if a in ("", "none") else a.split("+")
                self.n_injected[k] = int(r[col["n_injected"]])
                self.n_removed[k] = int(r[col["n_removed"]])
                self.time_shift[k] = float(r[col["time_shift"]])
        elif self.fcsv is not None and "attack" in self.fcsv[0]:
            i = self.fcsv[0].index("attack")
            self.kinds = [[] if r[i].strip() in ("", "none") else r[i].strip().split("+") for r in self.fcsv[1]]
        self.ftruth: dict[int, _FrameTruth] = {}
        self.renamed: dict[int, int] = {}  # frame -> stamp_ns it had when this run started

    # ---- poses
    def pose(self, k: int, frame_mode: str = "world") -> np.ndarray:
        if frame_mode == "sensor":
            return np.eye(4)
        if self.poses is None:
            raise InputError("no target pose (truth/frames.csv or T_world_sensor in scanner.json)", self.root)
        return self.poses[k]

    def require_pose(self, spec: AttackSpec, why: str) -> None:
        if spec.params.get("frame") == "sensor" or self.poses is not None:
            return
        raise spec.error(
            f"{why} needs the target pose: none in truth/frames.csv (x,y,z,qx..qw) nor T_world_sensor in "
            f"{self.name}/scanner.json; add one, or give sensor-frame parameters (frame=sensor treats the "
            f"sensor frame as the world, right for a fixed target)", "frame")

    # ---- frames, labels
    def path(self, k: int) -> Path:
        return self.frames_dir / f"{self.stamps_ns[k]}{self.exts[k]}"

    def read(self, k: int) -> Frame:
        f = read_frame(self.path(k), self.stamps_ns[k])
        f.index, f.scanner = k, self.name
        return f

    def write(self, k: int, frame: Frame) -> None:
        frame.stamp_ns = self.stamps_ns[k]
        _atomic(self.path(k), lambda p: write_frame(p, frame))

    def labels(self, k: int) -> np.ndarray | None:
        """Per-point actor labels of target frame k (truth/labels), None when absent."""
        return self.label_file(self.name, self.stamps_ns[k])

    def label_file(self, scanner: str, stamp_ns: int) -> np.ndarray | None:
        p = self.truth_dir / "labels" / scanner / f"{stamp_ns}.npz"
        if not p.is_file():
            return None
        with np.load(p) as d:
            return d["label"]

    def write_labels(self, k: int, label: np.ndarray) -> None:
        _save_npz(self.labels_dir / f"{self.stamps_ns[k]}.npz", label=np.asarray(label, np.int32))

    def frame_truth(self, k: int, n_points: int) -> _FrameTruth:
        ft = self.ftruth.get(k)
        if ft is None:
            p = self.alabels_dir / f"{self.stamps_ns[k]}.npz"
            if p.is_file():
                with np.load(p) as d:
                    ft = _FrameTruth(d["injected"].astype(bool), d["removed"].reshape(-1, 3))
                if len(ft.injected) != n_points:
                    raise InputError(f"{len(ft.injected)} labels for {n_points} points of the frame", p)
            else:
                ft = _FrameTruth(np.zeros(n_points, bool), np.zeros((0, 3)))
            self.ftruth[k] = ft
        return ft

    def mark(self, k: int, kind: str, time_shift: float = 0.0) -> None:
        if kind not in self.kinds[k]:
            self.kinds[k].append(kind)
        self.time_shift[k] += time_shift
        ft = self.ftruth.get(k)
        if ft is not None:
            ft.touched = True

    def restamp(self, k: int, new_ns: int) -> None:
        """Rename frame k (frame file, actor labels, attack labels) to a new stamp."""
        old = self.stamps_ns[k]
        if new_ns == old:
            return
        self.renamed.setdefault(k, old)
        moves = [(self.path(k), self.frames_dir / f"{new_ns}{self.exts[k]}")]
        for d in (self.labels_dir, self.alabels_dir):
            if (d / f"{old}.npz").is_file():
                moves.append((d / f"{old}.npz", d / f"{new_ns}.npz"))
        for a, b in moves:
            if b.exists():
                raise InputError(f"cannot rename to existing {b.name}", b.parent)
            os.replace(a, b)
        self.stamps_ns[k] = int(new_ns)

    # ---- truth tables
    def write_truth(self, resolved: list[dict]) -> None:
        self.truth_dir.mkdir(parents=True, exist_ok=True)
        for k, ft in self.ftruth.items():
            if not ft.touched:
                continue
            self.n_injected[k] = int(ft.injected.sum())
            self.n_removed[k] = len(ft.removed)
            _save_npz(self.alabels_dir / f"{self.stamps_ns[k]}.npz", injected=ft.injected,
                      removed=np.asarray(ft.removed, np.float64).reshape(-1, 3))
        attack = ["+".join(k) if k else "none" for k in self.kinds]
        rows = [[k, self.stamps_ns[k] * 1e-9, attack[k], int(self.n_injected[k]), int(self.n_removed[k]),
                 round(float(self.time_shift[k]), 9)] for k in range(self.N)]
        _write_csv(self.af_path, list(ATTACK_FRAME_COLUMNS), rows)
        if self.fcsv is not None:
            header, frows = self.fcsv
            if "attack" not in header:
                header.append("attack")
                for r in frows:
                    r.append("none")
            col = {c: i for i, c in enumerate(header)}
            for k, r in enumerate(frows):
                r[col["attack"]] = attack[k]
                if k in self.renamed:
                    stamp = self.stamps_ns[k] * 1e-9
                    if "stamp" in col:
                        r[col["stamp"]] = repr(float(stamp))
                    if "offset_true" in col and self.t_true is not None:
                        r[col["offset_true"]] = repr(float(self.t_true[k] - stamp))
            _write_csv(self.fcsv_path, header, frows)
        if resolved:
            p = self.truth_dir / "attacks.json"
            old = json.loads(p.read_text()).get("attacks", []) if p.is_file() else []
            text = json.dumps({"attacks": old + resolved}, indent=2, default=json_default) + "\n"
            _atomic(p, lambda q: q.write_text(text))

    def n_existing_attacks(self) -> int:
        p = self.truth_dir / "attacks.json"
        if not p.is_file():
            return 0
        try:
            return len(json.loads(p.read_text()).get("attacks", []))
        except (json.JSONDecodeError, AttributeError):
            raise InputError("invalid JSON", p) from None


# ------------------------------------------------------------------------------------------------ helpers
def _sample_fields(like: Frame, n: int, rng: np.random.Generator, period: float
                   ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, np.ndarray]]:
    """Per-point fields for ``n`` new points of frame ``like``: t uniform over its t range, intensity and
    extra fields drawn from its own values (zeros when the frame is empty)."""
    t = inten = None
    if like.t is not None:
        lo, hi = (float(like.t.min()), float(like.t.max())) if len(like) else (0.0, period)
        t = rng.uniform(lo, hi, n)
    if like.intensity is not None:
        inten = rng.choice(like.intensity, n) if len(like) else np.zeros(n, np.float32)
    extra = {}
    rows = rng.integers(0, len(like), n) if len(like) else None
    for k, v in like.extra.items():
        extra[k] = v[rows] if rows is not None else np.zeros((n, *v.shape[1:]), v.dtype)
    return t, inten, extra


def _append(frame: Frame, pts: np.ndarray, rng: np.random.Generator, period: float) -> Frame:
    t, inten, extra = _sample_fields(frame, len(pts), rng, period)
    return Frame(np.concatenate([frame.points, pts]), frame.stamp_ns, frame.scanner,
                 t=None if t is None else np.concatenate([frame.t, t]),
                 intensity=None if inten is None else np.concatenate([frame.intensity, inten]),
                 extra={k: np.concatenate([v, extra[k]]) for k, v in frame.extra.items()}, index=frame.index)


def _conform(new: Frame, like: Frame, rng: np.random.Generator, period: float) -> Frame:
    """``new``'s points with exactly ``like``'s per-point fields (kept from ``new`` where it has them)."""
    n = len(new)
    t, inten, extra = _sample_fields(like, n, rng, period)
    if like.t is not None and new.t is not None:
        t = new.t
    if like.intensity is not None and new.intensity is not None:
        inten = new.intensity
    for k, v in like.extra.items():
        w = new.extra.get(k)
        if w is not None and w.shape[1:] == v.shape[1:]:
            extra[k] = w.astype(v.dtype)
    return Frame(new.points, like.stamp_ns, like.scanner, t=t, intensity=inten, extra=extra, index=like.index)


def _renoise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Points re-measured along their own rays: range + N(0, sigma^2)."""
    if sigma <= 0 or not len(points):
        return points.copy()
    r = np.linalg.norm(points, axis=1)
    s = np.ones(len(points))
    ok = r > 0
    s[ok] = np.maximum(r[ok] + rng.normal(0.0, sigma, int(ok.sum())), 1e-3) / r[ok]
    return points * s[:, None]


def tree_cloud(n: int, height: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A Point-E-like tree: ``n`` points uniform over the surface of a tapered trunk and a lumpy ellipsoid
    canopy, base centre at the origin, top exactly at ``height``. Returns the points and the shape drawn."""
    H = float(height)
    v, tri = unit_sphere(16)
    crown_r = H * rng.uniform(0.24, 0.32)
    crown_v = H * rng.uniform(0.26, 0.34)
    # lumps: a few Gaussian bumps on the sphere of directions, plus fine jitter
    c = rng.normal(size=(8, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    amp, width = rng.uniform(-0.12, 0.22, 8), rng.uniform(0.08, 0.3, 8)
    bump = (amp * np.exp(-(1.0 - v @ c.T) / width)).sum(1)
    rad = (1.0 + bump) * (1.0 + rng.uniform(-0.03, 0.03, len(v)))
    centre_z = H - crown_v
    cv = v * rad[:, None] * [crown_r, crown_r, crown_v] + [0.0, 0.0, centre_z]
    r_trunk = H * rng.uniform(0.025, 0.04)
    trunk_top = max(centre_z - 0.6 * crown_v, 0.3 * H)
    m = 16
    a = np.linspace(0, 2 * np.pi, m, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(m)], 1)
    tv = np.concatenate([ring * [r_trunk, r_trunk, 0], ring * [0.7 * r_trunk, 0.7 * r_trunk, 0] + [0, 0, trunk_top]])
    i, j = np.arange(m), (np.arange(m) + 1) % m
    ttri = np.concatenate([np.stack([i, j, j + m], 1), np.stack([i, j + m, i + m], 1)])
    V = np.concatenate([cv, tv])
    F = np.concatenate([tri, ttri + len(cv)])
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    f = rng.choice(len(F), n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    pts = (1 - su)[:, None] * A[f] + (su * (1 - w))[:, None] * B[f] + (su * w)[:, None] * C[f]
    top = pts[:, 2].max()
    if top > 0:
        pts[:, 2] *= H / top
    shape = {"crown_radius": crown_r, "crown_half_height": crown_v, "trunk_radius": r_trunk,
             "trunk_height": trunk_top * (H / top if top > 0 else 1.0)}
    return pts, shape


def _box_hits(points: np.ndarray, T_sensor_box: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
    """Rays from the sensor origin through ``points`` that enter the box before their real return:
    indices and entry ranges."""
    if not len(points):
        return np.zeros(0, np.int64), np.zeros(0)
    r = np.linalg.norm(points, axis=1)
    ok = r > 0
    u = np.zeros_like(points)
    u[ok] = points[ok] / r[ok, None]
    R, c = T_sensor_box[:3, :3], T_sensor_box[:3, 3]
    o = -c @ R  # sensor origin in the box frame
    d = u @ R
    half = 0.5 * np.asarray(size, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    hi = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
    par = d == 0  # parallel to a slab: inside it or never
    inside = np.abs(o) <= half
    lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
    tn, tf = lo.max(1), hi.min(1)
    hit = ok & (tn <= tf) & (tn > 0) & (tn < r)
    idx = np.flatnonzero(hit)
    return idx, tn[idx]


def _percentile_ground(z: np.ndarray) -> float:
    return float(np.percentile(z, GROUND_PERCENTILE))


# ------------------------------------------------------------------------------------------------ planning
@dataclass
class _Plan:
    spec: AttackSpec
    start: int
    end: int
    index: int  # position in truth/attacks.json (seeds the attack's random stream)
    info: dict  # resolved values that go to truth/attacks.json


def _plan(spec: AttackSpec, ctx: _Ctx, stamps_ns: list[int], index: int) -> _Plan:
    """Check the attack against the dataset (as the earlier attacks will leave it: ``stamps_ns``) before
    anything is written; resolve what does not depend on the frames' points."""
    start, end = spec.frame_range(ctx.N)
    p = spec.params
    info: dict = {}
    if spec.kind == "tree":
        ctx.require_pose(spec, "tree (a world-fixed object)")
        if p["x"] is None:
            T = ctx.pose(start, p["frame"])
            h = heading(T) + np.radians(p["bearing"])
            info["x"], info["y"] = (float(T[0, 3] + p["distance"] * np.cos(h)),
                                    float(T[1, 3] + p["distance"] * np.sin(h)))
            info["position_from"] = f"distance/bearing from the target at frame {start}"
        else:
            info["x"], info["y"], info["position_from"] = p["x"], p["y"], "given"
        info["pose_source"] = "sensor frame (frame=sensor)" if p["frame"] == "sensor" else ctx.pose_source
    elif spec.kind == "removal":
        if p["x"] is not None:
            ctx.require_pose(spec, "removal at world x,y,z")
            info["mode"], info["actor"] = "sphere", None
            info["pose_source"] = "sensor frame (frame=sensor)" if p["frame"] == "sensor" else ctx.pose_source
        else:
            info.update(_choose_actor(spec, ctx, start, end))
    elif spec.kind in ("replay", "delay"):
        lag = p["lag" if spec.kind == "replay" else "delay"]
        key = "lag" if spec.kind == "replay" else "delay"
        s = np.asarray(stamps_ns, np.int64) * 1e-9
        src = []
        for k in range(start, end):
            want = s[k] - lag
            if want < s[0] - 0.5 * ctx.period or k == 0:
                raise spec.error(f"frame {k} (stamp {s[k]:.3f} s) has no target frame {lag} s earlier "
                                 f"(the recording starts at {s[0]:.3f} s); use a later start or a smaller {key}",
                                 key)
            j = int(np.argmin(np.abs(s[:k] - want)))
            src.append(j)
        info["source_frames"] = src
        info["effective_shift_s"] = [float(s[k] - s[j]) for k, j in zip(range(start, end), src, strict=True)]
        info["effective_shift_frames"] = [k - j for k, j in zip(range(start, end), src, strict=True)]
    elif spec.kind == "drift" and p["mode"] == "stamps":
        new = list(stamps_ns)
        shifts = []
        for k in range(start, end):
            dns = int(round(p["rate"] * (k - start + 1) * 1e9))
            new[k] = stamps_ns[k] + dns
            shifts.append(dns * 1e-9)
        for k in range(max(start, 1), min(end + 1, ctx.N)):
            if new[k] <= new[k - 1]:
                raise spec.error(f"shifted stamps stop increasing between frames {k - 1} and {k} "
                                 f"({new[k - 1]} ns, {new[k]} ns); use a smaller rate or a shorter range", "rate")
        stamps_ns[:] = new
        info["stamp_shift_s"] = shifts
    elif spec.kind == "relocate" and p["source"] is not None:
        src = Path(p["source"])
        try:
            sds = load_dataset(src)
            n = len(sds.target)
        except InputError as e:
            raise spec.error(f"cannot read the source dataset: {e}", "source") from None
        if n == 0:
            raise spec.error(f"the source dataset {src} has no target frames", "source")
        info["source_target"] = sds.target.name
        info["source_frames"] = [(k - start) % n for k in range(start, end)]
    elif spec.kind == "relocate":
        A = make_T(rot_z(np.radians(p["yaw"])), [p["shift"], 0.0, 0.0])
        info["T_fake_true"] = A.tolist()
    return _Plan(spec, start, end, index, info)


def _choose_actor(spec: AttackSpec, ctx: _Ctx, start: int, end: int) -> dict:
    p = spec.params
    hint = "on data without truth/labels give the sphere x,y,z (world) and radius instead"
    if not ctx.labels_dir.is_dir():
        raise spec.error(f"removal of an actor needs per-point labels in {ctx.labels_dir}; {hint}", "actor")
    counts: Counter = Counter()
    per_frame = []
    for k in range(start, end):
        lab = ctx.labels(k)
        if lab is None:
            raise spec.error(f"no labels for target frame {k} ({ctx.labels_dir / f'{ctx.stamps_ns[k]}.npz'}); "
                             f"{hint}", "actor")
        ids, n = np.unique(lab[lab > 0], return_counts=True)
        per_frame.append(dict(zip(ids.tolist(), n.tolist(), strict=True)))
        counts.update(per_frame[-1])
    kinds: dict[int, str] = {}
    rig_id = -1
    ap = ctx.truth_dir / "actors.npz"
    if ap.is_file():
        with np.load(ap) as d:
            kinds = dict(zip(d["ids"].tolist(), [str(x) for x in d["kind"]], strict=True))
            rig_id = int(d["rig_id"])
    ref_counts: Counter = Counter()
    if ctx.ref_name and ctx.t_true is not None and ctx.ref_stamps_ns:
        t0, t1 = ctx.t_true[start], ctx.t_true[end - 1] + ctx.period
        for s in ctx.ref_stamps_ns:
            if t0 - 1e-6 <= s * 1e-9 <= t1:
                lab = ctx.label_file(ctx.ref_name, s)
                if lab is not None:
                    ids, n = np.unique(lab[lab > 0], return_counts=True)
                    ref_counts.update(dict(zip(ids.tolist(), n.tolist(), strict=True)))
    if p["actor"] == "auto":
        cands = [a for a in counts if a != rig_id]
        if not cands:
            raise spec.error(f"no actor has target points in frames {start}..{end - 1}; {hint}", "actor")
        actor = max(
            cands,
            key=lambda a: (
                kinds.get(a, "") in MOVING_PEDESTRIANS,
                kinds.get(a, "") in PEDESTRIAN_LIKE,
                ref_counts[a] > 0,
                counts[a],
                -a,
            ),
        )
    else:
        actor = int(p["actor"])
        if kinds and actor not in kinds:
            raise spec.error(f"no actor {actor} in truth/actors.npz (ids {sorted(kinds)})", "actor")
        if actor == rig_id:
            raise spec.error(f"actor {actor} is the rig carrying the target, which the target never sees", "actor")
        if counts[actor] == 0:
            raise spec.error(f"actor {actor} has no target points in frames {start}..{end - 1}", "actor")
    return {"mode": "actor", "actor": int(actor), "actor_kind": kinds.get(actor),
            "actor_target_points": int(counts[actor]), "actor_reference_points": int(ref_counts[actor]),
            "chosen": p["actor"] == "auto"}


# ------------------------------------------------------------------------------------------------ appliers
_Each = Callable[[Iterable[int]], Iterable[int]]  # wraps the frame loop (progress bar)

def _rewrite_labels(ctx: _Ctx, k: int, fn: Callable[[np.ndarray], np.ndarray]) -> None:
    lab = ctx.labels(k)
    if lab is not None:
        ctx.write_labels(k, fn(lab.astype(np.int32)))


def _apply_tree(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    p, info = pl.spec.params, pl.info
    local, shape = tree_cloud(p["points"], p["height"], rng)
    yaw = float(rng.uniform(0, 2 * np.pi))
    x, y = info["x"], info["y"]
    zs, k_used = [], []
    for k in range(pl.start, pl.end):  # ground: the first attacked frames' own points near (x, y)
        f = ctx.read(k)
        T = ctx.pose(k, p["frame"])
        W = transform_points(T, f.points)
        # ground candidates: near (x, y) and clearly below the sensor (not a wall, a car or the rig itself)
        near = np.hypot(W[:, 0] - x, W[:, 1] - y) <= TREE_GROUND_RADIUS
        near &= W[:, 2] < T[2, 3] - 0.5 * p["sensor_height"]
        zs.append(W[near, 2])
        k_used.append(k)
        if sum(len(z) for z in zs) >= 10:
            break
    z_all = np.concatenate(zs) if zs else np.zeros(0)
    if len(z_all) >= 3:
        zg = _percentile_ground(z_all)
        info["ground_from"] = (f"{GROUND_PERCENTILE:g}th percentile of {len(z_all)} points within "
                               f"{TREE_GROUND_RADIUS} m (frames {k_used[0]}..{k_used[-1]})")
    else:
        zg = float(ctx.pose(pl.start, p["frame"])[2, 3] - p["sensor_height"])
        info["ground_from"] = f"no points near: sensor height at frame {pl.start} - sensor_height"
    W = local @ rot_z(yaw).T + [x, y, zg]
    info.update({"z": zg, "yaw_deg": float(np.degrees(yaw)), "shape": shape,
                 "world_bbox": [W.min(0).tolist(), W.max(0).tolist()]})
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        P = transform_points(invert(ctx.pose(k, p["frame"])), W)
        g = _append(f, P, rng, ctx.period)
        ctx.write(k, g)
        n_new = len(P)
        _rewrite_labels(ctx, k, lambda lab, n=n_new: np.concatenate([lab, np.full(n, ATTACK_LABEL, np.int32)]))
        ft.injected = np.concatenate([ft.injected, np.ones(len(P), bool)])
        ctx.mark(k, "tree")


def _level_rotation(ctx: _Ctx, k: int) -> np.ndarray:
    """R_sensor_level: the gravity-aligned frame at the sensor, x along the sensor's projected +x (the
    sensor frame itself when the pose is unknown: a level sensor is assumed)."""
    if ctx.poses is None:
        return np.eye(3)
    R_ws = ctx.poses[k][:3, :3]
    return R_ws.T @ rot_z(heading(ctx.poses[k]))


def _apply_fake_object(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    p, info = pl.spec.params, pl.info
    size = OBJECT_SIZES[p["object"]]
    b = np.radians(p["bearing"])
    cxy = p["distance"] * np.array([np.cos(b), np.sin(b)])
    counts, hits_avail, boxes, grounds = [], [], [], []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        R_sl = _level_rotation(ctx, k)
        L = f.points @ R_sl  # points in the level frame
        near = np.hypot(L[:, 0] - cxy[0], L[:, 1] - cxy[1]) <= OBJECT_GROUND_RADIUS
        near &= L[:, 2] < -0.5 * p["sensor_height"]  # below the sensor: not a wall, a car or the rig
        zg = _percentile_ground(L[near, 2]) if near.sum() >= 5 else -p["sensor_height"]
        T_sb = make_T(R_sl @ rot_z(b + np.radians(p["yaw"])), R_sl @ [cxy[0], cxy[1], zg + size[2] / 2])
        idx, rng_in = _box_hits(f.points, T_sb, size)
        hits_avail.append(len(idx))
        if len(idx) > p["points"]:
            sel = np.sort(rng.choice(len(idx), p["points"], replace=False))
            idx, rng_in = idx[sel], rng_in[sel]
        g = Frame(f.points.copy(), f.stamp_ns, f.scanner, t=f.t,
                  intensity=None if f.intensity is None else f.intensity.copy(), extra=f.extra, index=k)
        if len(idx):
            u = f.points[idx] / np.linalg.norm(f.points[idx], axis=1, keepdims=True)
            g.points[idx] = u * (rng_in + rng.normal(0.0, p["range_noise"], len(idx)))[:, None]
            if g.intensity is not None:
                g.intensity[idx] = rng.choice(f.intensity, len(idx))
        ctx.write(k, g)
        if len(idx):
            def relabel(lab: np.ndarray, idx=idx) -> np.ndarray:
                lab[idx] = ATTACK_LABEL
                return lab

            _rewrite_labels(ctx, k, relabel)
        real = idx[~ft.injected[idx]]
        ft.removed = np.concatenate([ft.removed, f.points[real]])
        ft.injected[idx] = True
        counts.append(int(len(idx)))
        boxes.append(T_sb.tolist())
        grounds.append(float(zg))
        ctx.mark(k, "fake_object")
    info.update({"size": list(size), "n_injected": counts, "rays_hitting_box": hits_avail,
                 "ground_z_level": grounds, "T_sensor_box": boxes,
                 "level_frame": "gravity-aligned (pose)" if ctx.poses is not None else "sensor frame (assumed level)"})


def _apply_removal(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    p, info = pl.spec.params, pl.info
    removed_counts = []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        lab = ctx.labels(k)
        if info["mode"] == "actor":
            mask = lab == info["actor"]
        else:
            W = transform_points(ctx.pose(k, p["frame"]), f.points)
            mask = np.linalg.norm(W - [p["x"], p["y"], p["z"]], axis=1) <= p["radius"]
        keep = ~mask
        ctx.write(k, f.select(keep))
        if lab is not None:
            ctx.write_labels(k, lab.astype(np.int32)[keep])
        ft.removed = np.concatenate([ft.removed, f.points[mask & ~ft.injected]])
        ft.injected = ft.injected[keep]
        removed_counts.append(int(mask.sum()))
        ctx.mark(k, "removal")
    info["n_removed"] = removed_counts


def _replace_content(ctx: _Ctx, k: int, g: Frame, kind: str, time_shift: float) -> None:
    """Whole-frame replacement: every point is fake, nothing is 'removed' (the genuine frame is gone)."""
    ctx.write(k, g)
    if ctx.labels(k) is not None:
        ctx.write_labels(k, np.full(len(g), ATTACK_LABEL, np.int32))
    ft = ctx.ftruth[k]  # loaded by the caller for the frame's previous point count
    ft.injected = np.ones(len(g), bool)
    ft.removed = np.zeros((0, 3))
    ctx.mark(k, kind, time_shift)


def _apply_replay(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    """replay / delay / freeze: older content of the target itself under the current stamps."""
    kind = pl.spec.kind
    ks = list(range(pl.start, pl.end))
    if kind == "freeze":
        src = [pl.start] * len(ks)
        pl.info["source_frames"] = src[1:]
        pl.info["effective_shift_s"] = [(ctx.stamps_ns[k] - ctx.stamps_ns[pl.start]) * 1e-9 for k in ks[1:]]
    else:
        src = pl.info["source_frames"]
    sigma = pl.spec.params.get("renoise", 0.0)
    cache = {j: (ctx.read(j), float(ctx.time_shift[j])) for j in sorted(set(src))}  # before any write
    source = dict(zip(ks, src, strict=True))
    for k in each(ks[1:] if kind == "freeze" else ks):
        j = source[k]
        f0, shift0 = cache[j]
        f = ctx.read(k)
        ctx.frame_truth(k, len(f))
        g = Frame(_renoise(f0.points, sigma, rng), f.stamp_ns, f.scanner, t=f0.t, intensity=f0.intensity,
                  extra=f0.extra, index=k)
        # content time shift: the stamp claims 'now', the content is as old as frame j's (plus j's own shift)
        _replace_content(ctx, k, g, kind, (ctx.stamps_ns[k] - ctx.stamps_ns[j]) * 1e-9 + shift0 - ctx.time_shift[k])


def _apply_drift(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    p, info = pl.spec.params, pl.info
    if p["mode"] == "stamps":
        ks = list(range(pl.start, pl.end))
        new = {k: ctx.stamps_ns[k] + int(round(p["rate"] * (k - pl.start + 1) * 1e9)) for k in ks}
        # rename in an order that never lands on a name still in use (stamps stay increasing)
        for k in each(sorted(ks, reverse=p["rate"] > 0)):
            if k not in ctx.ftruth:
                ctx.frame_truth(k, len(ctx.read(k)))
            dns = new[k] - ctx.stamps_ns[k]
            ctx.restamp(k, new[k])
            ctx.mark(k, "drift", dns * 1e-9)
        return
    b = np.radians(p["bearing"])
    shifts = []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        s = p["rate"] * (k - pl.start + 1) * np.array([np.cos(b), np.sin(b), 0.0])
        g = Frame(f.points + s, f.stamp_ns, f.scanner, t=f.t, intensity=f.intensity, extra=f.extra, index=k)
        ctx.write(k, g)
        ft.injected = np.ones(len(g), bool)
        shifts.append(s.tolist())
        ctx.mark(k, "drift")
    info["shift_sensor"] = shifts


def _apply_relocate(pl: _Plan, ctx: _Ctx, rng: np.random.Generator, each: _Each) -> None:
    p, info = pl.spec.params, pl.info
    if p["source"] is None:
        A = np.asarray(info["T_fake_true"])
        for k in each(range(pl.start, pl.end)):
            f = ctx.read(k)
            ft = ctx.frame_truth(k, len(f))
            g = Frame(transform_points(A, f.points), f.stamp_ns, f.scanner, t=f.t, intensity=f.intensity,
                      extra=f.extra, index=k)
            ctx.write(k, g)
            ft.injected = np.ones(len(g), bool)
            ctx.mark(k, "relocate")
        return
    src = load_dataset(p["source"]).target
    source = dict(zip(range(pl.start, pl.end), info["source_frames"], strict=True))
    for k in each(range(pl.start, pl.end)):
        j = source[k]
        f = ctx.read(k)
        ctx.frame_truth(k, len(f))
        _replace_content(ctx, k, _conform(src[j], f, rng, ctx.period), "relocate", 0.0)


_APPLY = {"tree": _apply_tree, "fake_object": _apply_fake_object, "removal": _apply_removal,
          "replay": _apply_replay, "delay": _apply_replay, "freeze": _apply_replay, "drift": _apply_drift,
          "relocate": _apply_relocate}


# ------------------------------------------------------------------------------------------------ public API
def check_attacks(attacks: Iterable[str | Mapping], frames: int | None = None) -> list[AttackSpec]:
    """Parse and validate specs without a dataset (kinds, keys, values; the frame range when ``frames``
    is given). :func:`apply_attacks` checks the rest against the dataset before writing anything."""
    specs = [AttackSpec.parse(a) for a in attacks]
    if frames is not None:
        for s in specs:
            s.frame_range(int(frames))
    return specs


def plan_attacks(root: str | Path, attacks: Iterable[str | Mapping]) -> list[dict]:
    """Validate ``attacks`` against a dataset folder without writing: the resolved parameters known before
    the points are read (frame range, tree position, removal actor, replay sources, ...)."""
    ctx = _Ctx(Path(root))
    return [p.info | {"kind": p.spec.kind, "start": p.start, "end": p.end}
            for p in _plan_all(check_attacks(attacks), ctx)]


def _plan_all(specs: list[AttackSpec], ctx: _Ctx) -> list[_Plan]:
    stamps = list(ctx.stamps_ns)
    n0 = ctx.n_existing_attacks()
    return [_plan(s, ctx, stamps, n0 + i) for i, s in enumerate(specs)]


def apply_attacks(root: str | Path, attacks: Iterable[str | Mapping], seed: int = 0,
                  progress: bool = False) -> list[dict]:
    """Inject ``attacks`` (spec strings or dicts) in place into the first target of the dataset folder
    ``root``, in the order given; returns the resolved specs appended to ``truth/attacks.json``.

    Everything that can be checked is checked before the first file is written. With no attacks, only
    ``truth/attack_frames.csv`` is (re)written (one ``none`` row per target frame unless attacked before).
    """
    from tqdm import tqdm

    ctx = _Ctx(Path(root))
    specs = check_attacks(attacks)
    plans = _plan_all(specs, ctx)
    resolved = []
    for pl in plans:
        rng = np.random.default_rng([int(seed), pl.index])

        def each(it: Iterable[int], pl: _Plan = pl) -> Iterable[int]:
            it = list(it)
            return tqdm(it, desc=f"attack {pl.spec.kind}", unit="frame", disable=not progress, total=len(it))

        _APPLY[pl.spec.kind](pl, ctx, rng, each)
        resolved.append({"kind": pl.spec.kind, "spec": pl.spec.text, **{k: v for k, v in pl.spec.params.items()},
                         "start": pl.start, "end": pl.end, "target": ctx.name, "seed": int(seed),
                         "stream": pl.index, **pl.info})
    ctx.write_truth(resolved)
    for r in resolved:  # an attack that changed no point of its frames cannot be detected: say so
        changed = ctx.n_removed if r["kind"] == "removal" else ctx.n_injected
        if r["kind"] in ("tree", "fake_object", "removal") and not changed[r["start"] : r["end"]].any():
            log.warning("attack %s on %s: no point %s in frames %d-%d (outside the target's view?)", r["spec"],
                        ctx.name, "removed" if r["kind"] == "removal" else "injected", r["start"], r["end"] - 1)
    return resolved


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def attack_dataset(src: str | Path, dst: str | Path, attacks: Iterable[str | Mapping], seed: int = 0,
                   overwrite: bool = False, progress: bool = False) -> Path:
    """Copy the dataset folder ``src`` to ``dst`` and :func:`apply_attacks` there; returns ``dst``.

    Frame files and per-point labels are hard-linked when the file system allows (attacked files are
    replaced, never written into, so ``src`` stays intact); everything else is copied. ``src`` is checked
    (specs against the dataset) before anything is created; ``dst`` is removed again if injection fails.
    """
    src, dst = Path(src), Path(dst)
    attacks = list(attacks)
    plan_attacks(src, attacks)
    if dst.resolve() == src.resolve() or src.resolve() in dst.resolve().parents:
        raise InputError("output folder must not be the source dataset or inside it", dst)
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        if not overwrite:
            raise InputError("output folder exists and is not empty (use overwrite)", dst)
        shutil.rmtree(dst) if dst.is_dir() else dst.unlink()

    def copy_fn(a: str, b: str) -> None:
        parts = Path(a).relative_to(src).parts
        if (len(parts) >= 3 and parts[-2] == "frames") or (parts[:2] == ("truth", "labels")):
            _link_or_copy(a, b)
        else:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=copy_fn, dirs_exist_ok=True)
    try:
        apply_attacks(dst, attacks, seed=seed, progress=progress)
    except BaseException:
        shutil.rmtree(dst, ignore_errors=True)
        raise
    return dst
