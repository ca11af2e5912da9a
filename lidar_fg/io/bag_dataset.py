"""One bag -> one dataset: several PointCloud2 topics (one scanner each, with its role), NavSatFix -> ``gnss.csv``,
Imu -> ``ahrs.csv``, ``/tf_static`` -> the GNSS lever arm and the IMU-to-scanner rotation; or new scanners added to
an existing dataset. ROS 1, ROS 2 (sqlite3) and MCAP bags, through ``rosbags`` (``docs/formats.md``, import).

    import_bag_dataset("drive.mcap", "ds", [CloudTopic("roadside", "/roadside/points", "reference", T_world_sensor=T),
                                            CloudTopic("car", "/car/points", "target")],
                       gnss_topic="/car/fix", imu_topic="/car/imu", crs="EPSG:32650")

Rules (what each file gets):

* frames: as :func:`lidar_fg.io.importers.import_bag` (header stamps, per-point time fields, stamp order);
* ``<nav scanner>/gnss.csv``: one row per ``sensor_msgs/NavSatFix`` with a fix (``status.status >= 0``, finite
  lat/lon/alt), ``t`` = ``header.stamp`` (the driver must stamp fixes with GNSS time: a fix stamped on the host
  clock carries that clock's error into the GNSS time), ``x, y, z`` projected into ``crs`` with pyproj
  (easting, northing, ellipsoidal height), ``sigma`` = the square root of the larger horizontal variance of
  ``position_covariance``, or ``gnss_sigma`` when the covariance type is unknown;
* ``<nav scanner>/ahrs.csv``: one row per ``sensor_msgs/Imu`` with an orientation (``orientation_covariance[0]``
  not -1), ``stamp`` = ``header.stamp`` (the scanner's host clock, as the format wants), the scanner's attitude
  ``R_grid_sensor = R_grid_enu R_enu_imu R_imu_sensor`` as roll, pitch, yaw (intrinsic Z-Y-X; ``R_grid_enu``: next
  item), ``sigma`` from ``orientation_covariance`` (the largest, in degrees) or ``ahrs_sigma``;
* headings: ROS orientations are in ENU (east, north, up), the projected CRS's axes are grid east and north; the
  two differ by the meridian convergence (-0.4 deg at the test's position in UTM zone 50, several degrees far from
  a zone's central meridian). With a GNSS topic the attitude is turned by the convergence at the fixes' median
  position (:func:`grid_convergence_deg`); without one it is left in ENU, with a warning;
* ``gnss_lever_arm`` of the nav scanner: the NavSatFix ``frame_id`` in the scanner's frame, from ``/tf_static``;
  ``R_imu_sensor`` likewise from the Imu's ``frame_id``. A frame the tree does not connect is an error when the
  messages name one; when they name none, the lever arm is zero (with a warning) and the IMU is taken as aligned
  with the scanner (with a warning).
"""

from __future__ import annotations

import functools
import json
import logging
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_fg.errors import InputError
from lidar_fg.files import write_text_atomic
from lidar_fg.geometry import T_from_xyz_quat, invert, make_T, rpy_from_T
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.io.importers import (
    bag_kind,
    bag_messages,
    open_bag,
    scan_cloud_topic,
    select_topic,
    stamp_ns,
    write_cloud_topic,
)
from lidar_fg.io.nav import latlon_to_crs
from lidar_fg.io.paths import check_name, check_output
from lidar_fg.types import AhrsSeries, GnssSeries, ScannerInfo

log = logging.getLogger(__name__)

NAVSATFIX = ("sensor_msgs/msg/NavSatFix", "sensor_msgs/NavSatFix")
IMU = ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
TF = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")
COVARIANCE_TYPE_UNKNOWN = 0


@dataclass
class CloudTopic:
    """One scanner to import: its name, its PointCloud2 topic, its role and what ``scanner.json`` needs."""

    scanner: str
    topic: str
    role: str = "target"
    model: str = "unknown"
    T_world_sensor: np.ndarray | None = None  # required for a reference (its surveyed pose)
    clock: str | None = None  # default: "gnss" for a reference, "ntp" for a target

    @classmethod
    def parse(cls, spec: str) -> CloudTopic:
        """``NAME[:ROLE[:MODEL]]=TOPIC`` (the CLI's ``--cloud``)."""
        left, sep, topic = spec.partition("=")
        if not sep or not topic or not left:
            raise InputError(f"--cloud {spec!r}: expected NAME[:ROLE[:MODEL]]=TOPIC, e.g. car:target=/car/points")
        parts = left.split(":")
        if len(parts) > 3:
            raise InputError(f"--cloud {spec!r}: expected NAME[:ROLE[:MODEL]]=TOPIC")
        return cls(parts[0], topic, *(parts[1:]))


class TfTree:
    """Static transforms from ``/tf_static``: ``lookup(a, b)`` gives ``T_a_b`` (points of frame b into frame a)."""

    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        self.parent[child.lstrip("/")] = (parent.lstrip("/"), T_parent_child)

    def _to_root(self, frame: str) -> tuple[str, np.ndarray]:
        T, seen = np.eye(4), set()
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            p, T_pc = self.parent[frame]
            T, frame = T_pc @ T, p
        return frame, T

    def lookup(self, a: str, b: str) -> np.ndarray | None:
        """``T_a_b``, or None when the tree does not connect the two frames."""
        a, b = a.lstrip("/"), b.lstrip("/")
        ra, T_ra = self._to_root(a)
        rb, T_rb = self._to_root(b)
        return invert(T_ra) @ T_rb if ra == rb else None

    def __len__(self) -> int:
        return len(self.parent)


def read_tf_static(reader, bag: Path) -> TfTree:
    tree = TfTree()
    for topic, info in reader.topics.items():
        if info.msgtype not in TF or topic.lstrip("/") != "tf_static":
            continue
        for _, msg in bag_messages(reader, bag, topic):
            for tr in msg.transforms:
                t, q = tr.transform.translation, tr.transform.rotation
                tree.add(tr.header.frame_id, tr.child_frame_id, T_from_xyz_quat([t.x, t.y, t.z], [q.x, q.y, q.z, q.w]))
    return tree


def _typed_topic(reader, bag: Path, topic: str, types: tuple[str, ...], what: str) -> str:
    if topic not in reader.topics:
        listing = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(reader.topics.items()))
        raise InputError(f"{what} topic '{topic}' not in bag (topics: {listing or 'none'})", bag)
    if reader.topics[topic].msgtype not in types:
        raise InputError(f"{what} topic '{topic}' is {reader.topics[topic].msgtype}, not {types[0]}", bag)
    return topic


def gnss_from_navsatfix(reader, bag: Path, topic: str, crs: str,
                        default_sigma: float) -> tuple[GnssSeries, str, tuple[float, float]]:
    """The topic's fixes as a :class:`GnssSeries` in ``crs`` (rules in the module docstring), their frame_id and
    their median (lat, lon)."""
    t, llh, sigma, frame_id, skipped, unknown = [], [], [], "", 0, 0
    for _, m in bag_messages(reader, bag, topic):
        frame_id = frame_id or m.header.frame_id
        if m.status.status < 0 or not np.all(np.isfinite([m.latitude, m.longitude, m.altitude])):
            skipped += 1
            continue
        t.append(stamp_ns(m) * 1e-9)
        llh.append((m.latitude, m.longitude, m.altitude))
        cov = np.asarray(m.position_covariance, float).reshape(3, 3)
        if m.position_covariance_type == COVARIANCE_TYPE_UNKNOWN or not np.all(np.isfinite(cov[:2, :2])):
            sigma.append(default_sigma)
            unknown += 1
        else:
            sigma.append(float(np.sqrt(max(cov[0, 0], cov[1, 1], 1e-8))))
    if not t:
        raise InputError(f"GNSS topic '{topic}' has no fix ({skipped} messages without one)", bag)
    if skipped:
        log.warning("%s: GNSS topic '%s': %d messages without a fix left out", bag, topic, skipped)
    if unknown:
        log.warning("%s: GNSS topic '%s': %d fixes without a covariance get sigma %.2f m", bag, topic, unknown,
                    default_sigma)
    order = np.argsort(t, kind="stable")
    t_s, llh_a, sig = np.asarray(t)[order], np.asarray(llh)[order], np.asarray(sigma)[order]
    keep = np.r_[True, np.diff(t_s) > 0]  # a repeated stamp: the first fix
    xyz = latlon_to_crs(llh_a[keep, 0], llh_a[keep, 1], llh_a[keep, 2], crs)
    where = (float(np.median(llh_a[:, 0])), float(np.median(llh_a[:, 1])))
    return GnssSeries(t_s[keep], xyz, sig[keep]), frame_id, where


def grid_convergence_deg(lat: float, lon: float, crs: str) -> float:
    """Angle (deg, counter-clockwise) from grid north to true north in ``crs`` at (lat, lon): the direction of a
    small step north, projected. An ENU heading becomes a grid heading by adding it."""
    a = latlon_to_crs(np.array([lat, lat + 1e-5]), np.array([lon, lon]), np.zeros(2), crs)
    d = a[1] - a[0]
    return float(np.degrees(np.arctan2(d[1], d[0])) - 90.0)


def ahrs_from_imu(reader, bag: Path, topic: str, R_imu_sensor_of, default_sigma_deg: float,
                  grid_turn_deg: float = 0.0) -> AhrsSeries:
    """The topic's orientations as the scanner's attitude (rules in the module docstring). ``R_imu_sensor_of``:
    frame_id -> the 3x3 rotation from the scanner frame into that IMU frame; ``grid_turn_deg``: the meridian
    convergence that takes ENU to the grid axes."""
    R_grid_enu = Rotation.from_euler("z", grid_turn_deg, degrees=True).as_matrix()
    stamps, rpy, sigma, skipped = [], [], [], 0
    for _, m in bag_messages(reader, bag, topic):
        q = m.orientation
        cov = np.asarray(m.orientation_covariance, float)
        quat = np.array([q.x, q.y, q.z, q.w])
        if cov[0] == -1 or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 0.5:
            skipped += 1
            continue
        R = R_grid_enu @ Rotation.from_quat(quat).as_matrix() @ R_imu_sensor_of(m.header.frame_id)
        stamps.append(stamp_ns(m) * 1e-9)
        rpy.append(rpy_from_T(make_T(R), degrees=True))
        c = cov.reshape(3, 3).diagonal()
        sigma.append(float(np.degrees(np.sqrt(c.max()))) if np.all(c > 0) and np.all(np.isfinite(c))
                     else default_sigma_deg)
    if not stamps:
        raise InputError(f"IMU topic '{topic}' has no orientation ({skipped} messages without one)", bag)
    if skipped:
        log.warning("%s: IMU topic '%s': %d messages without an orientation left out", bag, topic, skipped)
    order = np.argsort(stamps, kind="stable")
    s = np.asarray(stamps)[order]
    keep = np.r_[True, np.diff(s) > 0]
    rpy_a = np.asarray(rpy)[order][keep]
    rpy_a[:, 2] = np.degrees(np.unwrap(np.radians(rpy_a[:, 2])))  # a continuous heading
    return AhrsSeries(s[keep], rpy_a, np.asarray(sigma)[order][keep])


def import_bag_dataset(
    bag: str | Path,
    out: str | Path,
    clouds: list[CloudTopic],
    gnss_topic: str | None = None,
    imu_topic: str | None = None,
    nav_scanner: str | None = None,
    crs: str | None = None,
    gnss_sigma: float = 1.0,
    ahrs_sigma: float = 1.0,
    frame_format: str = "npz",
    overwrite: bool = False,
    add: bool = False,
    progress: bool = True,
) -> Path:
    """Import ``clouds`` (and the target's navigation) from one bag into the dataset folder ``out``; with ``add``
    the scanners join the existing dataset at ``out`` (its ``crs``, its other scanners untouched). Returns ``out``.
    ``nav_scanner``: the scanner the GNSS / IMU topics belong to (default: the only target among ``clouds``)."""
    bag, out = Path(bag), Path(out)
    if not clouds:
        raise InputError("nothing to import: give at least one point-cloud topic (--cloud NAME:ROLE=TOPIC)", bag)
    names = [c.scanner for c in clouds]
    for n in names:
        check_name(n, "scanner name (--cloud)")
    if len(set(names)) != len(names):
        raise InputError(f"scanner names repeat: {names}", bag)
    existing = None
    if add:
        existing = load_dataset(out)
        clash = sorted(set(names) & set(existing.recordings))
        if clash:
            raise InputError(f"the dataset already has scanner(s) {clash}", out / "dataset.json")
        crs = crs or existing.crs
        if crs and existing.crs and crs != existing.crs:
            raise InputError(f"--crs {crs} differs from the dataset's crs {existing.crs}", out / "dataset.json")
    else:
        check_output(out, "import", sources=(bag,), overwrite=overwrite)
    if (gnss_topic or imu_topic) and nav_scanner is None:
        targets = [c.scanner for c in clouds if c.role == "target"]
        if len(targets) != 1:
            raise InputError(f"{len(targets)} target clouds: say which one the GNSS / IMU belong to (--nav-scanner)",
                             bag)
        nav_scanner = targets[0]
    if nav_scanner is not None and nav_scanner not in names:
        raise InputError(f"--nav-scanner {nav_scanner!r} is not among the imported scanners {names}", bag)
    if gnss_topic and not crs:
        raise InputError("GNSS fixes need a projected CRS to go into (--crs, e.g. EPSG:32650)", bag)
    reader = open_bag(bag)
    dst = out.parent / f".{out.name}.import-{uuid.uuid4().hex[:8]}" if add else out
    try:
        tf = read_tf_static(reader, bag)
        # pass 1 for every topic before anything is written: a bad bag fails early
        scanned = []
        for c in clouds:
            topic = select_topic(reader, bag, c.topic)
            info = ScannerInfo(name=c.scanner, role=c.role, model=c.model, pattern="spinning", rate_hz=10.0,
                               T_world_sensor=c.T_world_sensor,
                               clock=c.clock or ("gnss" if c.role == "reference" else "ntp"))
            scanned.append((topic, *scan_cloud_topic(reader, bag, topic, info, True, True, progress)))
        gnss = ahrs = None
        if nav_scanner is not None:
            i = names.index(nav_scanner)
            topic_n, stamps_n, info_n = scanned[i]
            sensor_frame = info_n.extra.get("frame_id", "")
            turn = 0.0
            if gnss_topic:
                gnss, gnss_frame, where = gnss_from_navsatfix(reader, bag, _typed_topic(
                    reader, bag, gnss_topic, NAVSATFIX, "GNSS"), crs, gnss_sigma)
                info_n = _with_lever_arm(info_n, tf, sensor_frame, gnss_frame, bag)
                turn = grid_convergence_deg(*where, crs)
            elif imu_topic:
                log.warning("%s: no GNSS topic: the IMU headings stay in ENU (true north), not turned to the grid "
                            "of the dataset's CRS (the meridian convergence, up to a few degrees)", bag)
            if imu_topic:
                # resolved (and warned about) once per frame_id
                R_of = functools.lru_cache(maxsize=None)(lambda f: _R_imu_sensor(tf, f, sensor_frame, bag))
                ahrs = ahrs_from_imu(reader, bag, _typed_topic(reader, bag, imu_topic, IMU, "IMU"), R_of, ahrs_sigma,
                                     turn)
            scanned[i] = (topic_n, stamps_n, info_n)
        meta = {"source": {"path": str(bag), "format": bag_kind(bag),
                           "topics": {c.scanner: t for c, (t, _, _) in zip(clouds, scanned, strict=True)},
                           **({"gnss": gnss_topic} if gnss_topic else {}), **({"imu": imu_topic} if imu_topic else {})}}
        writer = DatasetWriter(dst, name=out.name, crs=crs, meta=meta, frame_format=frame_format,
                               overwrite=overwrite and not add, command="import", sources=(bag,))
        try:
            for topic, stamps, info in scanned:
                write_cloud_topic(reader, bag, topic, writer, info, stamps, progress)
            if gnss is not None:
                writer.write_gnss(nav_scanner, gnss)
            if ahrs is not None:
                writer.write_ahrs(nav_scanner, ahrs)
            writer.close()
            if add:
                _merge_into(out, dst, names, meta["source"], crs)
        except BaseException:
            shutil.rmtree(dst, ignore_errors=True)
            raise
    finally:
        reader.close()
        if add:
            shutil.rmtree(dst, ignore_errors=True)
    log.info("%s: %s %d scanner(s) %s%s%s", bag, "added" if add else "imported", len(names), names,
             f", GNSS {len(gnss)} fixes" if gnss is not None else "", f", AHRS {len(ahrs)} rows" if ahrs is not None
             else "")
    return out


def _with_lever_arm(info: ScannerInfo, tf: TfTree, sensor_frame: str, gnss_frame: str, bag: Path) -> ScannerInfo:
    if not gnss_frame or not sensor_frame:
        log.warning("%s: no frame_id on the %s; gnss_lever_arm left at zero", bag,
                    "GNSS fixes" if not gnss_frame else "point clouds")
        return info
    T = tf.lookup(sensor_frame, gnss_frame)
    if T is None:
        raise InputError(f"/tf_static does not connect the GNSS frame '{gnss_frame}' to the scanner frame "
                         f"'{sensor_frame}' ({len(tf)} static transforms): the lever arm is unknown", bag)
    d = info.to_dict()
    d["gnss_lever_arm"] = T[:3, 3].tolist()
    return ScannerInfo.from_dict(info.name, d)


def _R_imu_sensor(tf: TfTree, imu_frame: str, sensor_frame: str, bag: Path) -> np.ndarray:
    if imu_frame and sensor_frame and imu_frame.lstrip("/") == sensor_frame.lstrip("/"):
        return np.eye(3)
    if not imu_frame or not sensor_frame:
        log.warning("%s: no frame_id on the %s; the IMU is taken as aligned with the scanner", bag,
                    "IMU messages" if not imu_frame else "point clouds")
        return np.eye(3)
    T = tf.lookup(imu_frame, sensor_frame)
    if T is None:
        raise InputError(f"/tf_static does not connect the IMU frame '{imu_frame}' to the scanner frame "
                         f"'{sensor_frame}': the scanner's attitude is unknown", bag)
    return T[:3, :3]


def _merge_into(out: Path, new: Path, names: list[str], source: dict, crs: str | None) -> None:
    """Move the scanners just written to ``new`` into the dataset ``out`` and list them in its dataset.json (with
    ``crs`` when the dataset had none: the new GNSS is in it)."""
    meta = json.loads((out / "dataset.json").read_text())
    stray = [n for n in names if (out / n).exists()]
    if stray:
        raise InputError(f"folders {stray} exist in the dataset without being its scanners; move them away",
                         out / "dataset.json")
    if crs and not meta.get("crs"):
        meta["crs"] = crs
    for n in names:
        shutil.move(str(new / n), str(out / n))
    meta["scanners"] = list(meta.get("scanners", [])) + names
    meta.setdefault("added", []).append(source)
    write_text_atomic(out / "dataset.json", json.dumps(meta, indent=2) + "\n")
