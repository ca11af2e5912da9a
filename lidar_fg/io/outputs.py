"""Output files of ``lidar-fg sync`` / ``detect`` with the exact columns of ``docs/formats.md``.

``sync.csv`` and ``integrity.csv`` have exactly one row per target frame, in frame order; numbers
that were not estimated are NaN. Readers check the columns and the one-row-per-frame rule. ``tests.csv``
(one row per frame and test that ran), ``suspects.json`` and ``reference_map.npz`` have readers here too.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.files import write_text_atomic
from lidar_fg.geometry import T_from_xyz_quat
from lidar_fg.io.tables import read_table, write_table
from lidar_fg.io.trajectory import write_tum
from lidar_fg.types import FrameStatus

NAN = float("nan")
VERDICTS = ("clean", "spoofed", "unverifiable")
TEST_COLUMNS = ("frame", "test", "statistic", "dof", "p_value", "alpha", "threshold", "rejected", "n_points")


@dataclass
class SyncRow:
    """One row of ``sync.csv``: the estimate for one target frame."""

    frame: int
    stamp: float
    t_est: float = NAN
    offset: float = NAN
    offset_sigma: float = NAN
    ref_frame: int = -1
    similarity: float = NAN
    x: float = NAN
    y: float = NAN
    z: float = NAN
    qx: float = NAN
    qy: float = NAN
    qz: float = NAN
    qw: float = NAN
    status: str = FrameStatus.UNVERIFIABLE.value
    reason: str = ""  # why the status is not ok (empty for ok)

    def __post_init__(self) -> None:
        self.status = FrameStatus(self.status).value


@dataclass
class IntegrityRow:
    """One row of ``integrity.csv``: the integrity verdict for one target frame."""

    frame: int
    verdict: str = "unverifiable"
    p_value: float = NAN
    statistic: float = NAN
    dof: float = NAN
    test: str = ""
    n_suspect_points: int = 0

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")


SYNC_COLUMNS = tuple(f.name for f in fields(SyncRow))
INTEGRITY_COLUMNS = tuple(f.name for f in fields(IntegrityRow))


def _check_frames(frames: Sequence[int], path: Path, n_expected: int | None) -> None:
    frames = list(frames)
    if frames != list(range(len(frames))):
        bad = next(i for i, f in enumerate(frames) if f != i)
        raise InputError(f"rows must be frames 0..N-1 in order; row {bad} has frame {frames[bad]}", path)
    if n_expected is not None and len(frames) != n_expected:
        raise InputError(f"{len(frames)} rows for {n_expected} target frames (one row per frame)", path)


def write_sync_csv(path: str | Path, rows: Sequence[SyncRow], n_frames: int | None = None) -> Path:
    path = Path(path)
    _check_frames([r.frame for r in rows], path, n_frames)
    return write_table(path, SYNC_COLUMNS, (astuple(r) for r in rows))


def read_sync_csv(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    cols = read_table(path, [c for c in SYNC_COLUMNS if c != "reason"], text_columns=["status", "reason"])
    if "reason" not in cols:  # written before the column existed
        cols["reason"] = np.full(len(cols["frame"]), "", dtype=object)
    _check_frames(cols["frame"].tolist(), path, None)
    return cols


def write_integrity_csv(path: str | Path, rows: Sequence[IntegrityRow], n_frames: int | None = None) -> Path:
    path = Path(path)
    _check_frames([r.frame for r in rows], path, n_frames)
    return write_table(path, INTEGRITY_COLUMNS, (astuple(r) for r in rows))


def read_integrity_csv(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    cols = read_table(path, INTEGRITY_COLUMNS, text_columns=["verdict", "test"])
    _check_frames(cols["frame"].tolist(), path, None)
    return cols


def write_trajectory_tum(path: str | Path, rows: Sequence[SyncRow]) -> Path:
    """``trajectory.tum`` on the corrected time base (``t_est``); frames without an estimate are left out."""
    t = np.array([r.t_est for r in rows], dtype=float)
    xyz = np.array([[r.x, r.y, r.z] for r in rows], dtype=float).reshape(-1, 3)
    q = np.array([[r.qx, r.qy, r.qz, r.qw] for r in rows], dtype=float).reshape(-1, 4)
    ok = np.isfinite(t) & np.isfinite(xyz).all(1) & np.isfinite(q).all(1)
    T = np.full((len(rows), 4, 4), np.nan)
    if ok.any():
        T[ok] = T_from_xyz_quat(xyz[ok], q[ok])
    return write_tum(path, t, T)


def clean_json(o: object) -> object:
    """NaN/inf -> null and numpy -> Python, so summary.json is strict JSON."""
    if isinstance(o, Mapping):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return clean_json(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def flatten(d: Mapping, prefix: str = "") -> dict:
    """Nested mappings -> one level, keys joined by dots (``{"a": {"b": 1}}`` -> ``{"a.b": 1}``)."""
    out: dict = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out |= flatten(v, key + ".")
        else:
            out[key] = v
    return out


def write_summary(path: str | Path, summary: Mapping, indent: int | None = 2) -> Path:
    """``summary.json`` (or any JSON output, e.g. ``calibration.json``): strict JSON (NaN written as null),
    written atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(clean_json(summary), indent=indent, allow_nan=False) + "\n")
    return path


def write_suspects(path: str | Path, suspects: Sequence[Mapping]) -> Path:
    """``suspects.json``: flagged clusters (frame, test, p_value, centroid, bbox, n_points)."""
    return write_summary(path, {"suspects": list(suspects)})


# ------------------------------------------------------------------------------------------------ detect outputs
@dataclass
class TestSeries:
    """One test of ``tests.csv`` as per-frame arrays (NaN / False where the test has no row or did not run)."""

    name: str
    statistic: np.ndarray
    dof: np.ndarray
    p_value: np.ndarray
    alpha: np.ndarray
    threshold: np.ndarray
    rejected: np.ndarray
    n_points: np.ndarray

    @property
    def ran(self) -> np.ndarray:
        return np.isfinite(self.p_value) | np.isfinite(self.statistic)

    @property
    def nominal_alpha(self) -> float:
        """The test's alpha (the median over frames when it varies, e.g. alpha / number of tests run)."""
        a = self.alpha[np.isfinite(self.alpha)]
        return float(np.median(a)) if a.size else math.nan

    def alpha_text(self) -> str:
        a = self.alpha[np.isfinite(self.alpha)]
        if not a.size:
            return "–"
        if np.ptp(a) <= 1e-12 * a.max():
            return f"{a[0]:g}"
        return f"{np.median(a):.3g} (median; {a.min():.3g}–{a.max():.3g})"



def _parse_flag(v: str, path: Path, lineno: int) -> float:
    s = v.strip().lower()
    if s in ("1", "1.0", "true"):
        return 1.0
    if s in ("0", "0.0", "false"):
        return 0.0
    if s in ("", "nan"):
        return math.nan
    raise InputError(f"column 'rejected': cannot parse {v!r} as 0/1 (data row {lineno})", path)


def read_tests_csv(path: str | Path, n_frames: int, order: Sequence[str] = ()) -> dict[str, TestSeries]:
    """``tests.csv`` -> {test: TestSeries} over frames 0..n_frames-1, the tests named in ``order`` first, then
    the others in file order."""
    path = Path(path)
    cols = read_table(path, TEST_COLUMNS, text_columns=["test", "rejected"])
    frames = np.asarray(cols["frame"])
    if frames.size and (frames.dtype.kind != "i" or frames.min() < 0 or frames.max() >= n_frames):
        raise InputError(
            f"frame numbers must be integers in 0..{n_frames - 1} (integrity.csv has {n_frames} rows)", path
        )
    names = list(dict.fromkeys(str(t) for t in cols["test"]))
    names = [t for t in order if t in names] + [t for t in names if t not in order]
    rejected = np.array([_parse_flag(v, path, i + 1) for i, v in enumerate(cols["rejected"])])
    out: dict[str, TestSeries] = {}
    for name in names:
        rows = np.flatnonzero(cols["test"] == name)
        f = frames[rows]
        if np.unique(f).size != f.size:
            dup = int(f[np.flatnonzero(np.bincount(f) > 1)[0]]) if f.size else -1
            raise InputError(f"test {name!r} has more than one row for frame {dup}", path)

        def col(c: str, rows: np.ndarray = rows, f: np.ndarray = f) -> np.ndarray:
            a = np.full(n_frames, np.nan)
            a[f] = np.asarray(cols[c], dtype=float)[rows]
            return a

        rej = np.zeros(n_frames, dtype=bool)
        rej[f] = rejected[rows] == 1.0
        out[name] = TestSeries(
            name, col("statistic"), col("dof"), col("p_value"), col("alpha"), col("threshold"), rej, col("n_points")
        )
    return out



def read_json_file(path: Path) -> object:
    """Any JSON value from ``path`` (:class:`InputError` naming the file when unreadable)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read JSON ({e})", path) from None


def read_suspects(path: Path) -> list[dict]:
    """``suspects.json``: the list of flagged clusters."""
    d = read_json_file(path)
    sus = d.get("suspects") if isinstance(d, Mapping) else None
    if not isinstance(sus, list) or not all(isinstance(s, Mapping) for s in sus):
        raise InputError('expected {"suspects": [{...}, ...]}', path)
    return [dict(s) for s in sus]


def read_reference_map(path: Path) -> np.ndarray:
    """``reference_map.npz``: the finite (M, 3) map points."""
    try:
        with np.load(path) as d:
            if "points" not in d.files:
                raise InputError(f"no 'points' array (keys: {d.files})", path)
            pts = np.asarray(d["points"], dtype=float)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read NPZ ({e})", path) from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"'points' must be (M, 3), got {pts.shape}", path)
    return pts[np.isfinite(pts).all(1)]
