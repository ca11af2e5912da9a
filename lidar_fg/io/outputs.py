"""Output files of ``lidar-fg sync`` / ``detect`` with the exact columns of DESIGN.md section 6.

``sync.csv`` and ``integrity.csv`` have exactly one row per target frame, in frame order; numbers
that were not estimated are NaN. Readers check the columns and the one-row-per-frame rule.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.geometry import T_from_xyz_quat
from lidar_fg.io.tables import read_table, write_table
from lidar_fg.io.trajectory import write_tum
from lidar_fg.types import FrameStatus

NAN = float("nan")
VERDICTS = ("clean", "spoofed", "unverifiable")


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
    cols = read_table(path, SYNC_COLUMNS, text_columns=["status"])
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


def _clean_json(o: object) -> object:
    """NaN/inf -> null and numpy -> Python, so summary.json is strict JSON."""
    if isinstance(o, Mapping):
        return {str(k): _clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean_json(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def write_summary(path: str | Path, summary: Mapping) -> Path:
    """``summary.json``: strict JSON (NaN written as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean_json(summary), indent=2, allow_nan=False) + "\n")
    return path


def write_suspects(path: str | Path, suspects: Sequence[Mapping]) -> Path:
    """``suspects.json``: flagged clusters (frame, test, p_value, centroid, bbox, n_points)."""
    return write_summary(path, {"suspects": list(suspects)})
