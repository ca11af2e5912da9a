"""GNSS/AHRS files and the pyproj conversion to the dataset CRS."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_fg.errors import InputError
from lidar_fg.io.nav import crs_to_latlon, latlon_to_crs, read_ahrs_csv, read_gnss_csv, write_gnss_csv
from lidar_fg.types import GnssSeries


def test_epsg6677_origin_is_zero():
    # Japan Plane Rectangular CS IX (EPSG:6677) has its origin at 36 N, 139 deg 50 min E.
    xyz = latlon_to_crs(np.array([36.0]), np.array([139.0 + 50.0 / 60.0]), np.array([40.0]), "EPSG:6677")
    np.testing.assert_allclose(xyz[0], [0.0, 0.0, 40.0], atol=1e-6)


def test_epsg6677_known_point_and_round_trip():
    # Toyosu campus (35.6603 N, 139.7963 E) lies ~37.6 km south and ~3.3 km west of the origin;
    # the northing of a latitude offset is ~110.95 km/deg near 36 N (scale factor 0.9999 on the meridian).
    lat, lon = np.array([35.6603]), np.array([139.7963])
    xyz = latlon_to_crs(lat, lon, np.array([5.0]), "EPSG:6677")
    assert -3500 < xyz[0, 0] < -3100  # easting
    assert -37800 < xyz[0, 1] < -37500  # northing
    back = crs_to_latlon(xyz, "EPSG:6677")
    np.testing.assert_allclose(back[0], [35.6603, 139.7963, 5.0], atol=1e-9)


def test_gnss_latlon_file_is_projected(tmp_path):
    t = np.array([0.0, 0.1, 0.2])
    xyz = np.array([[-3300.0, -37600.0, 5.0], [-3299.0, -37600.0, 5.0], [-3298.0, -37601.0, 5.1]])
    write_gnss_csv(tmp_path / "gnss.csv", GnssSeries(t, xyz, np.full(3, 0.02)), latlon_crs="EPSG:6677")
    assert (tmp_path / "gnss.csv").read_text().startswith("t,lat,lon,h,sigma")
    g = read_gnss_csv(tmp_path / "gnss.csv", crs="EPSG:6677")
    np.testing.assert_allclose(g.xyz, xyz, atol=1e-5)
    with pytest.raises(InputError, match="no 'crs'"):
        read_gnss_csv(tmp_path / "gnss.csv", crs=None)


def test_gnss_bad_inputs(tmp_path):
    p = tmp_path / "gnss.csv"
    p.write_text("t,x,y,z\n0.0,1,2,3\n0.2,1,2,3\n0.1,1,2,3\n")
    with pytest.raises(InputError, match="decreasing GNSS time"):
        read_gnss_csv(p)
    p.write_text("t,x,y,z\n0.0,1,2,3\n0.0,1,2,3\n")
    with pytest.raises(InputError, match="duplicate GNSS time"):
        read_gnss_csv(p)
    p.write_text("t,x,y\n0.0,1,2\n")
    with pytest.raises(InputError, match=r"missing column\(s\) \['z'\]"):
        read_gnss_csv(p)
    p.write_text("t,x,y,z\n0.0,1,abc,3\n")
    with pytest.raises(InputError, match="cannot parse 'abc'"):
        read_gnss_csv(p)
    p.write_text("t,x,y,z\n0.0,1,nan,3\n")
    with pytest.raises(InputError, match="non-finite position"):
        read_gnss_csv(p)


def test_gnss_interpolation():
    g = GnssSeries([0.0, 1.0], [[0, 0, 0], [10, 20, 30]], [0.02, 0.02])
    np.testing.assert_allclose(g.position_at(0.25), [2.5, 5.0, 7.5])
    assert np.isnan(g.position_at(1.5)).all()


def test_ahrs_default_sigma(tmp_path):
    p = tmp_path / "ahrs.csv"
    p.write_text("stamp,roll,pitch,yaw\n0.0,0.1,0.2,90\n0.1,0.1,0.2,91\n")
    a = read_ahrs_csv(p)
    np.testing.assert_allclose(a.rpy_deg[1], [0.1, 0.2, 91])
    np.testing.assert_allclose(a.sigma, 1.0)
