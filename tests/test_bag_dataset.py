"""One bag -> one dataset (lidar_fg.io.bag_dataset): two PointCloud2 topics with their roles, NavSatFix -> gnss.csv
in the CRS, Imu -> the scanner's attitude through /tf_static, the lever arm from /tf_static; a scanner added to an
existing dataset; the CLI. Bags written here with rosbags (ROS 2 sqlite3 and MCAP, ROS 1)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation
from test_import import make_cloud, make_msg

from lidar_fg.cli import main
from lidar_fg.errors import InputError
from lidar_fg.io import load_dataset
from lidar_fg.io.bag_dataset import CloudTopic, TfTree, import_bag_dataset
from lidar_fg.io.nav import latlon_to_crs

T0 = 1_700_000_000_000_000_000
CRS = "EPSG:32650"
LAT, LON, ALT = 39.9, 116.4, 50.0
# static transforms: base_link -> lidar (yawed 90 deg), -> gps, -> imu_link (upside down)
R_BASE_LIDAR = Rotation.from_euler("z", 90, degrees=True).as_matrix()
P_BASE_LIDAR = np.array([1.0, 0.0, 1.5])
P_BASE_GPS = np.array([0.0, 0.5, 2.0])
R_BASE_IMU = Rotation.from_euler("x", 180, degrees=True).as_matrix()
P_BASE_IMU = np.array([0.2, 0.0, 0.5])
Q_WORLD_IMU = Rotation.from_euler("ZYX", [30, 2, -1], degrees=True)  # the IMU's orientation in ENU


def _tf(ts, parent: str, child: str, R: np.ndarray, p: np.ndarray, ros1: bool):
    T = ts.types
    q = Rotation.from_matrix(R).as_quat()
    return T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}),
                                        stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def write_drive(path: Path, kind: str, frames: int = 6) -> Path:
    """A roadside reference cloud, a car cloud, the car's fixes (one without a fix) and IMU, and /tf_static."""
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # the ROS 1 store lacks it (a bag carries its definition)
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    T = ts.types
    h = {"seq": 0} if ros1 else {}
    w = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap"
                                           else StoragePlugin.SQLITE3)
    pc2, fix, imu, tfm = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/Imu",
                          "tf2_msgs/msg/TFMessage")

    def stamp(ns: int):
        return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)

    with w:
        c_ref = w.add_connection("/roadside/points", pc2, typestore=ts)
        c_car = w.add_connection("/car/points", pc2, typestore=ts)
        c_fix = w.add_connection("/car/fix", fix, typestore=ts)
        c_imu = w.add_connection("/car/imu", imu, typestore=ts)
        c_tf = w.add_connection("/tf_static", tfm, typestore=ts)
        tfs = [_tf(ts, "base_link", "car_lidar", R_BASE_LIDAR, P_BASE_LIDAR, ros1),
               _tf(ts, "base_link", "gps", np.eye(3), P_BASE_GPS, ros1),
               _tf(ts, "base_link", "imu_link", R_BASE_IMU, P_BASE_IMU, ros1)]
        w.write(c_tf, T0, ser(T[tfm](transforms=tfs), tfm))
        for k in range(frames):
            s = T0 + k * 100_000_000
            for conn, frame_id, seed in ((c_ref, "roadside", k), (c_car, "car_lidar", 100 + k)):
                msg = make_msg(ts, ros1, s, make_cloud("velodyne_be", s, seed=seed))
                msg.header.frame_id = frame_id
                w.write(conn, s + 1, ser(msg, pc2))
            status = T["sensor_msgs/msg/NavSatStatus"](status=-1 if k == 2 else 0, service=1)
            cov = np.diag([0.04, 0.09, 0.16]).reshape(-1)
            m = T[fix](header=T["std_msgs/msg/Header"](**h, stamp=stamp(s), frame_id="gps"), status=status,
                       latitude=LAT + 1e-5 * k, longitude=LON, altitude=ALT, position_covariance=cov,
                       position_covariance_type=2)
            w.write(c_fix, s + 2, ser(m, fix))
            q = Q_WORLD_IMU.as_quat()
            m = T[imu](header=T["std_msgs/msg/Header"](**h, stamp=stamp(s + 5_000_000), frame_id="imu_link"),
                       orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                       orientation_covariance=np.diag([1e-4, 1e-4, 4e-4]).reshape(-1),
                       angular_velocity=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                       angular_velocity_covariance=np.zeros(9),
                       linear_acceleration=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.8),
                       linear_acceleration_covariance=np.zeros(9))
            w.write(c_imu, s + 3, ser(m, imu))
    return next(path.glob("*.mcap")) if kind == "mcap" else path


CLOUDS = [CloudTopic("roadside", "/roadside/points", "reference", "vlp32", T_world_sensor=np.eye(4)),
          CloudTopic("car", "/car/points", "target", "avia")]


@pytest.mark.parametrize("kind", ["mcap", "ros2", "ros1"])
def test_one_bag_gives_reference_target_gnss_ahrs_and_lever_arm(tmp_path: Path, kind: str) -> None:
    bag = write_drive(tmp_path / ("drive.bag" if kind == "ros1" else "drive"), kind)
    out = import_bag_dataset(bag, tmp_path / "ds", CLOUDS, gnss_topic="/car/fix", imu_topic="/car/imu", crs=CRS,
                             progress=False)
    ds = load_dataset(out)
    assert ds.crs == CRS and [r.name for r in ds.references] == ["roadside"] and ds.target.name == "car"
    assert len(ds.reference) == len(ds.target) == 6
    assert len(ds.target[0].points) == 48 and ds.target.info.model == "avia"  # make_cloud's 48 points
    # GNSS: 5 fixes (the one without a fix left out), projected with pyproj, sigma the larger horizontal one
    g = ds.target.gnss
    assert len(g) == 5
    k = np.array([0, 1, 3, 4, 5])
    np.testing.assert_allclose(g.t, (T0 + k * 100_000_000) * 1e-9)
    np.testing.assert_allclose(g.xyz, latlon_to_crs(LAT + 1e-5 * k, np.full(5, LON), np.full(5, ALT), CRS), atol=1e-6)
    np.testing.assert_allclose(g.sigma, 0.3)
    # lever arm: the antenna in the lidar frame
    arm = R_BASE_LIDAR.T @ (P_BASE_GPS - P_BASE_LIDAR)
    np.testing.assert_allclose(ds.target.info.gnss_lever_arm, arm, atol=1e-9)
    # AHRS: the lidar's attitude, R_grid_enu R_enu_imu R_imu_lidar; the grid turn is pyproj's meridian convergence
    # at the fixes' median position (-0.385 deg here)
    from pyproj import Proj

    k_med = np.median(k)
    conv = Proj(CRS).get_factors(LON, LAT + 1e-5 * k_med).meridian_convergence
    R = Rotation.from_euler("z", conv, degrees=True).as_matrix() @ Q_WORLD_IMU.as_matrix() @ R_BASE_IMU.T @ R_BASE_LIDAR
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX", degrees=True)
    a = ds.target.ahrs
    assert len(a) == 6
    np.testing.assert_allclose(a.rpy_deg, np.tile([roll, pitch, yaw], (6, 1)), atol=1e-6)
    np.testing.assert_allclose(a.sigma, np.degrees(0.02), rtol=1e-9)
    np.testing.assert_allclose(a.stamp[0], (T0 + 5_000_000) * 1e-9)
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["source"]["topics"] == {"roadside": "/roadside/points", "car": "/car/points"}


def test_add_a_scanner_to_an_existing_dataset(tmp_path: Path) -> None:
    bag = write_drive(tmp_path / "drive", "mcap")
    out = import_bag_dataset(bag, tmp_path / "ds", CLOUDS[:1], crs=CRS, progress=False)
    assert [r.name for r in load_dataset(out).recordings.values()] == ["roadside"]
    import_bag_dataset(bag, out, CLOUDS[1:], gnss_topic="/car/fix", add=True, progress=False)
    ds = load_dataset(out)
    assert list(ds.recordings) == ["roadside", "car"] and len(ds.target.gnss) == 5
    assert not list(tmp_path.glob(".ds.import-*"))  # the temporary folder is gone
    with pytest.raises(InputError, match="already has scanner"):
        import_bag_dataset(bag, out, CLOUDS[1:], add=True, progress=False)
    # a dataset without a crs takes the one its new GNSS is in
    bare = import_bag_dataset(bag, tmp_path / "bare", CLOUDS[:1], progress=False)
    assert load_dataset(bare).crs is None
    import_bag_dataset(bag, bare, CLOUDS[1:], gnss_topic="/car/fix", crs=CRS, add=True, progress=False)
    ds = load_dataset(bare)
    assert ds.crs == CRS
    np.testing.assert_allclose(ds.target.gnss.xyz[0], latlon_to_crs([LAT], [LON], [ALT], CRS)[0], atol=1e-6)


def test_bad_requests_fail_before_writing(tmp_path: Path) -> None:
    bag = write_drive(tmp_path / "drive", "mcap")
    with pytest.raises(InputError, match="need a projected CRS"):
        import_bag_dataset(bag, tmp_path / "a", CLOUDS, gnss_topic="/car/fix", progress=False)
    with pytest.raises(InputError, match="not in bag"):
        import_bag_dataset(bag, tmp_path / "b", CLOUDS, imu_topic="/car/nothing", progress=False)
    with pytest.raises(InputError, match="is sensor_msgs/msg/PointCloud2, not sensor_msgs/msg/NavSatFix"):
        import_bag_dataset(bag, tmp_path / "c", CLOUDS, gnss_topic="/car/points", crs=CRS, progress=False)
    two_targets = [CLOUDS[1], CloudTopic("car2", "/roadside/points", "target")]
    with pytest.raises(InputError, match="--nav-scanner"):
        import_bag_dataset(bag, tmp_path / "d", two_targets, imu_topic="/car/imu", progress=False)
    assert not any((tmp_path / n).exists() for n in "abcd")
    with pytest.raises(InputError, match="NAME"):
        CloudTopic.parse("/car/points")


def test_tf_tree_lookup() -> None:
    tf = TfTree()
    T_ab = np.eye(4)
    T_ab[:3, 3] = [1, 2, 3]
    T_ac = np.eye(4)
    T_ac[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    tf.add("a", "b", T_ab)
    tf.add("/a", "c", T_ac)
    np.testing.assert_allclose(tf.lookup("b", "c"), np.linalg.inv(T_ab) @ T_ac)
    np.testing.assert_allclose(tf.lookup("c", "c"), np.eye(4))
    assert tf.lookup("b", "elsewhere") is None


def test_cli_imports_two_scanners_and_navigation(tmp_path: Path, capsys) -> None:
    bag = write_drive(tmp_path / "drive", "mcap")
    pose = tmp_path / "T.txt"
    np.savetxt(pose, np.eye(4))
    assert main(["import", str(bag), "--out", str(tmp_path / "ds"),
                 "--cloud", "roadside:reference:vlp32=/roadside/points", "--cloud", "car:target=/car/points",
                 "--gnss-topic", "/car/fix", "--imu-topic", "/car/imu", "--crs", CRS,
                 "--T-world-sensor", f"roadside={pose}"]) == 0
    assert "scanners ['roadside', 'car']" in capsys.readouterr().out
    ds = load_dataset(tmp_path / "ds")
    assert ds.reference.info.model == "vlp32" and len(ds.target.ahrs) == 6
    assert main(["import", str(bag), "--out", str(tmp_path / "x"), "--gnss-topic", "/car/fix"]) == 2


def test_sync_and_detect_read_a_bag_directly(tmp_path: Path, capsys) -> None:
    """``sync BAG --cloud ...`` imports the bag into OUT_dataset (as ``import`` would), then syncs it: one row per
    target frame; a second run into the same folders replaces the dataset it imported."""
    from lidar_fg.io.outputs import read_sync_csv

    bag = write_drive(tmp_path / "drive", "mcap")
    pose = tmp_path / "T.txt"
    np.savetxt(pose, np.eye(4))
    topics = ["--cloud", "roadside:reference:vlp32=/roadside/points", "--cloud", "car:target=/car/points",
              "--gnss-topic", "/car/fix", "--imu-topic", "/car/imu", "--crs", CRS,
              "--T-world-sensor", f"roadside={pose}"]
    assert main(["import", str(bag), "--out", str(tmp_path / "ds"), *topics]) == 0
    out = tmp_path / "out"
    for _ in range(2):
        assert main(["sync", str(bag), "--out", str(out), "--quiet", *topics]) == 0
    imported, expected = load_dataset(tmp_path / "out_dataset"), load_dataset(tmp_path / "ds")
    assert [r.name for r in imported.recordings.values()] == [r.name for r in expected.recordings.values()]
    np.testing.assert_array_equal(imported.target.gnss.xyz, expected.target.gnss.xyz)
    assert len(read_sync_csv(out / "sync.csv")["frame"]) == len(expected.target) == 6
    det = tmp_path / "det"
    assert main(["detect", str(bag), "--out", str(det), "--dataset-out", str(tmp_path / "det_ds"), "--quiet",
                 *topics]) == 0
    assert (det / "integrity.csv").is_file() and (tmp_path / "det_ds" / "dataset.json").is_file()
    capsys.readouterr()
    assert main(["sync", str(bag), "--out", str(tmp_path / "o2"), "--quiet"]) == 2  # a bag needs its --cloud topics
    assert "--cloud NAME:ROLE" in capsys.readouterr().err
    for inside in (out / "ds", tmp_path):  # --dataset-out inside --out, or --out inside it
        assert main(["sync", str(bag), "--out", str(out), "--dataset-out", str(inside), *topics]) == 2
        assert "must lie beside each other" in capsys.readouterr().err
    mine = tmp_path / "mine_dataset"  # an existing dataset not imported from this bag is never replaced
    (mine / "notes.txt").parent.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["sync", str(bag), "--out", str(tmp_path / "mine"), *topics]) == 2
    assert "was not imported from this bag" in capsys.readouterr().err and (mine / "notes.txt").is_file()
    assert main(["sync", str(tmp_path / "ds"), "--out", str(tmp_path / "o3"), "--cloud", "a:target=/x"]) == 2
    assert "read a bag; this is not one" in capsys.readouterr().err
