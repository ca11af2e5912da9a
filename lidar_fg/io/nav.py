"""GNSS and AHRS CSV files, and geographic -> projected conversion with pyproj.

``gnss.csv``: ``t`` (GNSS time, s), then either ``x, y, z`` already in the dataset CRS or
``lat, lon, h`` (WGS84 degrees, ellipsoidal height in m), and ``sigma`` (m, optional, default 0.02).
Projected coordinates are always easting/northing order (``x`` east, ``y`` north), whatever axis
order the CRS declares (EPSG:6677 declares northing first).

``ahrs.csv``: ``stamp`` (scanner clock, s), ``roll, pitch, yaw`` (deg), ``sigma`` (deg, optional).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.io.tables import read_table, write_columns
from lidar_fg.types import AhrsSeries, GnssSeries

DEFAULT_GNSS_SIGMA = 0.02
DEFAULT_AHRS_SIGMA = 1.0
#: |yaw| above this (deg) is no heading: ten turns leave room for an unwrapped heading, not for garbage
MAX_YAW_DEG = 3600.0


@lru_cache(maxsize=16)
def _transformer(src: str, dst: str):
    from pyproj import Transformer

    return Transformer.from_crs(src, dst, always_xy=True)


def latlon_to_crs(lat: np.ndarray, lon: np.ndarray, h: np.ndarray, crs: str) -> np.ndarray:
    """WGS84 lat/lon (deg) + ellipsoidal height -> (N, 3) easting, northing, height in ``crs``."""
    x, y = _transformer("EPSG:4326", crs).transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.column_stack([x, y, np.asarray(h, float)])


def crs_to_latlon(xyz: np.ndarray, crs: str) -> np.ndarray:
    """Inverse of :func:`latlon_to_crs`: (N, 3) -> (N, 3) lat, lon, h."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    lon, lat = _transformer(crs, "EPSG:4326").transform(xyz[:, 0], xyz[:, 1])
    return np.column_stack([lat, lon, xyz[:, 2]])


def _check_time(t: np.ndarray, path: Path, name: str) -> None:
    if not np.all(np.isfinite(t)):
        raise InputError(f"non-finite {name} in data row {int(np.argmin(np.isfinite(t))) + 1}", path)
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        kind = "duplicate" if d[i - 1] == 0 else "decreasing"
        raise InputError(f"{kind} {name} {t[i]!r} in data row {i + 1} (previous {t[i - 1]!r})", path)


def read_gnss_csv(path: str | Path, crs: str | None = None) -> GnssSeries:
    """Read ``gnss.csv``; lat/lon files need the dataset ``crs`` to project into."""
    path = Path(path)
    try:
        with path.open() as fh:
            header = fh.readline().strip().split(",")
    except UnicodeDecodeError:
        raise InputError("not a text CSV file (binary content)", path) from None
    geographic = "lat" in header
    cols = read_table(path, ["t", "lat", "lon", "h"] if geographic else ["t", "x", "y", "z"], optional=["sigma"])
    _check_time(cols["t"].astype(float), path, "GNSS time t")
    if geographic:
        if not crs:
            raise InputError("GNSS given as lat/lon but the dataset has no 'crs' to project into", path)
        xyz = latlon_to_crs(cols["lat"], cols["lon"], cols["h"], crs)
    else:
        xyz = np.column_stack([cols["x"], cols["y"], cols["z"]]).astype(float)
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise InputError(f"non-finite position in data row {int(np.argmax(bad)) + 1}", path)
    sigma = cols.get("sigma", np.full(len(xyz), DEFAULT_GNSS_SIGMA)).astype(float)
    _check_positive(sigma, path, "GNSS sigma (m)")
    return GnssSeries(cols["t"].astype(float), xyz, sigma)


def write_gnss_csv(path: str | Path, gnss: GnssSeries, latlon_crs: str | None = None) -> Path:
    """Write ``gnss.csv``; with ``latlon_crs`` the positions are written as WGS84 lat/lon/h."""
    if latlon_crs:
        llh = crs_to_latlon(gnss.xyz, latlon_crs)
        cols = {"t": gnss.t, "lat": llh[:, 0], "lon": llh[:, 1], "h": llh[:, 2], "sigma": gnss.sigma}
    else:
        cols = {"t": gnss.t, "x": gnss.xyz[:, 0], "y": gnss.xyz[:, 1], "z": gnss.xyz[:, 2], "sigma": gnss.sigma}
    return write_columns(path, cols)


def read_ahrs_csv(path: str | Path) -> AhrsSeries:
    path = Path(path)
    cols = read_table(path, ["stamp", "roll", "pitch", "yaw"], optional=["sigma"])
    _check_time(cols["stamp"].astype(float), path, "AHRS stamp")
    rpy = np.column_stack([cols["roll"], cols["pitch"], cols["yaw"]]).astype(float)
    for a, name, limit in zip(rpy.T, ("roll", "pitch", "yaw"), (180.0, 180.0, MAX_YAW_DEG), strict=True):
        _reject_rows(a, np.isfinite(a) & (np.abs(a) <= limit), path, name, f"must be finite and within +-{limit:g} deg",
                     unit=" deg")
    sigma = cols.get("sigma", np.full(len(rpy), DEFAULT_AHRS_SIGMA)).astype(float)
    _check_positive(sigma, path, "AHRS sigma (deg)")
    return AhrsSeries(cols["stamp"].astype(float), rpy, sigma)


def _check_positive(a: np.ndarray, path: Path, what: str) -> None:
    _reject_rows(a, np.isfinite(a) & (a > 0), path, what, "must be a finite number > 0")


def _reject_rows(a: np.ndarray, ok: np.ndarray, path: Path, what: str, rule: str, unit: str = "") -> None:
    """:class:`InputError` naming the first data row where ``ok`` is false, its value and the ``rule``."""
    if not ok.all():
        row = int(np.argmin(ok))
        raise InputError(f"{what} {float(a[row])!r}{unit} in data row {row + 1}: {rule}", path)


def write_ahrs_csv(path: str | Path, ahrs: AhrsSeries) -> Path:
    return write_columns(
        path,
        {
            "stamp": ahrs.stamp,
            "roll": ahrs.rpy_deg[:, 0],
            "pitch": ahrs.rpy_deg[:, 1],
            "yaw": ahrs.rpy_deg[:, 2],
            "sigma": ahrs.sigma,
        },
    )
