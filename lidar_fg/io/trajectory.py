"""TUM and KITTI trajectory files (the formats evo reads).

TUM: one line per pose, ``timestamp tx ty tz qx qy qz qw``, ``#`` comments allowed.
KITTI: one line per pose, the 12 row-major values of the upper 3x4 of ``T_world_sensor``, no times.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.files import write_text_atomic
from lidar_fg.geometry import T_from_xyz_quat, xyz_quat_from_T


def _load_rows(path: Path, width: int) -> np.ndarray:
    if not path.is_file():
        raise InputError("file not found", path)
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != width:
            raise InputError(f"line {lineno}: expected {width} values, got {len(parts)}", path)
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise InputError(f"line {lineno}: not a number in {s!r}", path) from None
    a = np.asarray(rows, dtype=np.float64).reshape(-1, width)
    if not np.all(np.isfinite(a)):
        raise InputError(f"non-finite value on data line {int(np.argmin(np.isfinite(a).all(1))) + 1}", path)
    return a


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Return times (N,) and poses (N, 4, 4); times must increase."""
    path = Path(path)
    a = _load_rows(path, 8)
    if np.any(np.diff(a[:, 0]) <= 0):
        i = int(np.argmax(np.diff(a[:, 0]) <= 0)) + 1
        raise InputError(f"timestamps do not increase at pose {i} ({a[i, 0]!r} after {a[i - 1, 0]!r})", path)
    return a[:, 0], T_from_xyz_quat(a[:, 1:4], a[:, 4:8]).reshape(-1, 4, 4)


def write_tum(path: str | Path, times: np.ndarray, T_world_sensor: np.ndarray) -> Path:
    """Write poses at times; rows with a non-finite time or pose are skipped (TUM has no NaN)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    T = np.asarray(T_world_sensor, dtype=np.float64).reshape(-1, 4, 4)
    ok = np.isfinite(times) & np.isfinite(T).all(axis=(1, 2))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    if ok.any():
        xyz, q = xyz_quat_from_T(T[ok])
        for t, p, r in zip(times[ok], xyz, q, strict=True):
            lines.append(f"{t:.9f} " + " ".join(f"{v:.6f}" for v in p) + " " + " ".join(f"{v:.9f}" for v in r))
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


def read_kitti(path: str | Path) -> np.ndarray:
    """Return poses (N, 4, 4)."""
    a = _load_rows(Path(path), 12)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    return T


def write_kitti(path: str | Path, T_world_sensor: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    T = np.asarray(T_world_sensor, dtype=np.float64).reshape(-1, 4, 4)
    np.savetxt(path, T[:, :3, :].reshape(-1, 12), fmt="%.9e")
    return path
