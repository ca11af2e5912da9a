"""TUM/KITTI trajectories and the run outputs (sync.csv, integrity.csv, trajectory.tum, summary.json)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.errors import InputError
from lidar_fg.geometry import T_from_xyz_quat, invert, make_T, xyz_quat_from_T
from lidar_fg.io.outputs import (
    INTEGRITY_COLUMNS,
    SYNC_COLUMNS,
    IntegrityRow,
    SyncRow,
    read_integrity_csv,
    read_sync_csv,
    write_integrity_csv,
    write_summary,
    write_sync_csv,
    write_trajectory_tum,
)
from lidar_fg.io.trajectory import read_kitti, read_tum, write_kitti, write_tum


def _poses(n=20, seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return np.stack([make_T(R[i], rng.normal(scale=1e4, size=3)) for i in range(n)])


def test_tum_round_trip(tmp_path):
    T = _poses()
    t = 1.7e9 + np.arange(len(T)) * 0.1
    write_tum(tmp_path / "a.tum", t, T)
    t2, T2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(t2, t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(T2[:, :3, 3], T[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(T2[:, :3, :3], T[:, :3, :3], atol=1e-8)


def test_tum_format_is_what_evo_reads(tmp_path):
    T = make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1, 2, 3])
    write_tum(tmp_path / "a.tum", [5.0], T[None])
    line = (tmp_path / "a.tum").read_text().splitlines()[1].split()
    assert len(line) == 8
    np.testing.assert_allclose([float(v) for v in line], [5, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-9)


def test_kitti_round_trip(tmp_path):
    T = _poses(5)
    np.testing.assert_allclose(read_kitti(write_kitti(tmp_path / "k.txt", T)), T, atol=1e-4)


def test_real_kitti_poses(real_data):
    T = read_kitti(real_data / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt")
    assert len(T) >= 3
    np.testing.assert_allclose(
        T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.tile(np.eye(3), (len(T), 1, 1)), atol=1e-5
    )


def test_trajectory_bad_inputs(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("0 1 2 3 0 0 0 1\n0 1 2 3 0 0 0 1\n")
    with pytest.raises(InputError, match="do not increase"):
        read_tum(p)
    p.write_text("# c\n0 1 2 3 0 0 1\n")
    with pytest.raises(InputError, match="line 2: expected 8 values, got 7"):
        read_tum(p)


def test_geometry_helpers():
    T = _poses(4)
    np.testing.assert_allclose(invert(T) @ T, np.tile(np.eye(4), (4, 1, 1)), atol=1e-9)
    xyz, q = xyz_quat_from_T(T)
    np.testing.assert_allclose(T_from_xyz_quat(xyz, q), T, atol=1e-9)
    assert (q[:, 3] >= 0).all()


def test_sync_csv_columns_and_round_trip(tmp_path):
    why = "0 of 9 points usable: G-ICP needs 20, in distinct voxels"  # commas survive the CSV round trip
    rows = [SyncRow(0, 1.0, reason=why), SyncRow(1, 1.1, 1.3, 0.2, 0.004, 3, 0.8, 1, 2, 3, 0, 0, 0, 1, "ok")]
    write_sync_csv(tmp_path / "sync.csv", rows, n_frames=2)
    header = (tmp_path / "sync.csv").read_text().splitlines()[0]
    assert header == ("frame,stamp,t_est,offset,offset_sigma,ref_frame,similarity,x,y,z,qx,qy,qz,qw,status,reason")
    assert tuple(header.split(",")) == SYNC_COLUMNS
    back = read_sync_csv(tmp_path / "sync.csv")
    assert list(back["status"]) == ["unverifiable", "ok"]
    assert list(back["reason"]) == [why, ""]
    assert np.isnan(back["t_est"][0]) and back["t_est"][1] == 1.3
    assert back["ref_frame"].tolist() == [-1, 3]


def test_one_row_per_frame_enforced(tmp_path):
    with pytest.raises(InputError, match="2 rows for 3 target frames"):
        write_sync_csv(tmp_path / "s.csv", [SyncRow(0, 1.0), SyncRow(1, 1.1)], n_frames=3)
    with pytest.raises(InputError, match="row 1 has frame 2"):
        write_sync_csv(tmp_path / "s.csv", [SyncRow(0, 1.0), SyncRow(2, 1.1)])
    with pytest.raises(ValueError):
        SyncRow(0, 1.0, status="fine")


def test_integrity_csv(tmp_path):
    rows = [IntegrityRow(0, "clean", 0.4, 10.2, 9, "chi2_global"), IntegrityRow(1, "spoofed", 1e-9, 80, 9, "fdr", 412)]
    write_integrity_csv(tmp_path / "i.csv", rows)
    assert (tmp_path / "i.csv").read_text().splitlines()[0] == ",".join(INTEGRITY_COLUMNS)
    back = read_integrity_csv(tmp_path / "i.csv")
    assert list(back["verdict"]) == ["clean", "spoofed"] and back["n_suspect_points"].tolist() == [0, 412]
    with pytest.raises(ValueError):
        IntegrityRow(0, "maybe")


def test_trajectory_tum_skips_unestimated(tmp_path):
    rows = [SyncRow(0, 1.0), SyncRow(1, 1.1, 1.3, 0.2, 0.004, 3, 0.8, 1, 2, 3, 0, 0, 0, 1, "ok")]
    t, T = read_tum(write_trajectory_tum(tmp_path / "trajectory.tum", rows))
    assert t.tolist() == [1.3]
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])


def test_summary_is_strict_json(tmp_path):
    write_summary(tmp_path / "s.json", {"rmse": float("nan"), "n": np.int64(3), "a": np.array([1.0, np.inf])})
    assert json.loads((tmp_path / "s.json").read_text()) == {"rmse": None, "n": 3, "a": [1.0, None]}
