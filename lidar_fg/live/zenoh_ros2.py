"""Live ROS 2 over Zenoh, without a ROS installation: ``sensor_msgs/PointCloud2`` in, estimates and verdicts out.

ROS 2 with ``rmw_zenoh`` carries every topic on a Zenoh key ``<domain>/<topic>/<dds type>/<type hash>`` with the
message CDR-encoded as its payload. :class:`ZenohBridge` subscribes to the target's point-cloud topic (any type
hash: ``<domain>/<topic>/sensor_msgs::msg::dds_::PointCloud2_/*``), decodes each message with ``rosbags`` into a
:class:`~lidar_fg.types.Frame` (stamp from the header, per-point times from a ``t`` / ``time`` / ``timestamp``
field as ``lidar-fg import`` reads them), pushes it to a :class:`~lidar_fg.live.session.LiveSession` and
publishes, per frame:

* ``<prefix>/<target>/pose``: ``geometry_msgs/msg/PoseWithCovarianceStamped`` (frame ``map``: the world frame
  moved to the reference scanner, see :mod:`lidar_fg.io.mcap_out`; stamp = the estimated reference time,
  covariance = the pose marginal, rotation and translation swapped into ROS's [x y z rx ry rz] order);
* ``<prefix>/<target>/result``: ``std_msgs/msg/String`` holding the frame's sync.csv and integrity.csv rows as JSON.

Tested end to end on loopback (two Zenoh peers in one machine, ``tests/test_live.py``), not against a ROS 2 node:
there is no ROS here. What is not done: a ROS 2 subscriber of ``rmw_zenoh`` may expect the attachment it writes
itself (sequence number, source time, publisher id); this bridge sends none, so check that a ROS node receives
the results before relying on it. Received attachments are ignored. GNSS and IMU are read from the dataset
folder (``gnss.csv``, ``ahrs.csv``), not from live topics. The bridge's publishers (and :func:`publish_frames`)
block rather than drop when the link is congested; a message a publisher elsewhere drops never arrives and gets no
row (a ROS sensor driver publishing best-effort can lose frames before they reach Zenoh).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_fg.config import Config
from lidar_fg.io.importers import frame_from_pointcloud2
from lidar_fg.io.mcap_out import MAP_FRAME, McapResults, finite_json
from lidar_fg.io.outputs import IntegrityRow, SyncRow
from lidar_fg.live.session import LiveResult, LiveSession
from lidar_fg.types import Frame, FrameStatus

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
STRING = "std_msgs/msg/String"


@dataclass
class ZenohConfig(Config):
    """Where the bridge connects and which topics it uses."""

    mode: str = "peer"  # "peer" or "client" (client: through a Zenoh router such as rmw_zenoh's zenohd)
    connect: list[str] = field(default_factory=list)  # e.g. ["tcp/127.0.0.1:7447"]
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False  # find peers by multicast (off: only the endpoints above)
    domain_id: int = 0  # ROS_DOMAIN_ID
    points_topic: str = "points"  # the target's PointCloud2 topic (ROS name, leading '/' optional)
    output_prefix: str = "lidar_fg"  # results on <prefix>/<target>/pose and <prefix>/<target>/result

    choices = {"mode": ("peer", "client")}


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def dds_type(typename: str) -> str:
    """``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs::msg::dds_::PointCloud2_`` (rmw_zenoh's key part)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def ros2_key(domain_id: int, topic: str, typename: str, typestore=None) -> str:
    """The Zenoh key of a ROS 2 topic under rmw_zenoh: ``<domain>/<topic>/<dds type>/<RIHS01 type hash>``."""
    ts = typestore or _typestore()
    return f"{domain_id}/{topic.strip('/')}/{dds_type(typename)}/{ts.hash_rihs01(typename)}"


def zenoh_config(cfg: ZenohConfig):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    if cfg.connect:
        c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        c.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    return c


def _never_drop() -> dict:
    """Publisher options that block instead of dropping when the link is congested (Zenoh drops by default: a burst
    of point clouds lost 5 of 13 on a loaded machine)."""
    import zenoh

    return {"congestion_control": zenoh.CongestionControl.BLOCK, "reliability": zenoh.Reliability.RELIABLE}


# ------------------------------------------------------------------------------------------------ messages
def frame_from_cdr(raw: bytes, typestore=None, where: str = "zenoh") -> Frame:
    """A ``sensor_msgs/PointCloud2`` CDR payload -> :class:`Frame` (ValueError on a bad message)."""
    ts = typestore or _typestore()
    try:
        msg = ts.deserialize_cdr(raw, POINTCLOUD2)
    except Exception as e:  # rosbags raises several kinds on truncated or foreign payloads
        raise ValueError(f"not a CDR sensor_msgs/PointCloud2 ({type(e).__name__}: {e})") from None
    stamp = f"{msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}"
    return frame_from_pointcloud2(msg, Path(where), f"{where}: stamp {stamp}")


def pointcloud2_cdr(frame: Frame, frame_id: str = "lidar", typestore=None) -> bytes:
    """A frame as a CDR ``sensor_msgs/PointCloud2``: x y z float32, per-point time ``t`` float32 (s since the
    stamp) when the frame has it, intensity float32 when it has it."""
    ts = typestore or _typestore()
    T = ts.types
    cols = [("x", frame.points[:, 0]), ("y", frame.points[:, 1]), ("z", frame.points[:, 2])]
    if frame.intensity is not None:
        cols.append(("intensity", frame.intensity))
    if frame.t is not None:
        cols.append(("t", frame.t))
    data = np.column_stack([np.asarray(c, "<f4") for _, c in cols]).astype("<f4") if len(frame.points) else \
        np.zeros((0, len(cols)), "<f4")
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, (n, _) in enumerate(cols)]
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=frame.stamp_ns // 1_000_000_000,
                                               nanosec=frame.stamp_ns % 1_000_000_000), frame_id=frame_id)
    step = 4 * len(cols)
    msg = T[POINTCLOUD2](header=header, height=1, width=len(data), fields=fields, is_bigendian=False,
                         point_step=step, row_step=step * len(data),
                         data=np.frombuffer(data.tobytes(), np.uint8), is_dense=True)
    return bytes(ts.serialize_cdr(msg, POINTCLOUD2))


def pose_cdr(row: SyncRow, covariance: np.ndarray | None, origin_world: np.ndarray, typestore=None) -> bytes:
    """A sync row as a CDR ``geometry_msgs/PoseWithCovarianceStamped`` in the ``map`` frame."""
    ts = typestore or _typestore()
    T = ts.types
    t = row.t_est if np.isfinite(row.t_est) else row.stamp
    ns = int(round(t * 1e9)) if np.isfinite(t) else 0
    p = np.array([row.x, row.y, row.z]) - origin_world
    cov = np.zeros(36)
    if covariance is not None and np.all(np.isfinite(covariance)):
        # ours: [rot, trans] in the sensor frame (GTSAM's right perturbation); ROS: [x y z rx ry rz] along the axes
        # of the header's frame (map)
        R = Rotation.from_quat([row.qx, row.qy, row.qz, row.qw]).as_matrix()
        A = np.kron(np.eye(2), R)
        order = [3, 4, 5, 0, 1, 2]
        cov = (A @ np.asarray(covariance, float) @ A.T)[np.ix_(order, order)].reshape(-1)
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(row.qx), y=float(row.qy), z=float(row.qz),
                                                     w=float(row.qw)))
    msg = T[POSE](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000,
                                                                               nanosec=ns % 1_000_000_000),
                                        frame_id=MAP_FRAME),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov))
    return bytes(ts.serialize_cdr(msg, POSE))


def result_json(result: LiveResult) -> str:
    return json.dumps({"sync": finite_json(asdict(result.row)), "integrity": finite_json(asdict(result.verdict)),
                       "latency_s": result.seconds})


def string_cdr(text: str, typestore=None) -> bytes:
    ts = typestore or _typestore()
    return bytes(ts.serialize_cdr(ts.types[STRING](data=text), STRING))


def string_from_cdr(raw: bytes, typestore=None) -> str:
    ts = typestore or _typestore()
    return ts.deserialize_cdr(raw, STRING).data


# ------------------------------------------------------------------------------------------------ bridge
class ZenohBridge:
    """Subscribes to the target's PointCloud2 over Zenoh, pushes each frame to ``session``, publishes results.

    Frames are queued as they arrive and processed in arrival order on the caller's thread (:meth:`run`); none
    is dropped (a backlog is logged). A message that does not decode still yields its result (``unverifiable``,
    the reason in the row). ``on_result`` is called with each :class:`LiveResult`; ``mcap`` gets every result too.
    """

    def __init__(self, session: LiveSession, cfg: ZenohConfig | None = None, mcap: str | Path | None = None,
                 on_result: Callable[[LiveResult], None] | None = None):
        import zenoh

        self.session, self.cfg, self.on_result = session, cfg or ZenohConfig(), on_result
        self.ts = _typestore()
        self.results: list[LiveResult] = []
        self._queue: queue.Queue[bytes] = queue.Queue()
        c, name = self.cfg, session.target.name
        self.points_key = f"{c.domain_id}/{c.points_topic.strip('/')}/{dds_type(POINTCLOUD2)}/*"
        self.pose_key = ros2_key(c.domain_id, f"{c.output_prefix}/{name}/pose", POSE, self.ts)
        self.result_key = ros2_key(c.domain_id, f"{c.output_prefix}/{name}/result", STRING, self.ts)
        self._mcap = McapResults(mcap, name, session.origin_world) if mcap else None
        self._z = self._sub = None
        try:
            self._z = zenoh.open(zenoh_config(self.cfg))
            self._pub_pose = self._z.declare_publisher(self.pose_key, **_never_drop())
            self._pub_result = self._z.declare_publisher(self.result_key, **_never_drop())
            self._sub = self._z.declare_subscriber(self.points_key, lambda s: self._queue.put(s.payload.to_bytes()))
        except BaseException:
            self.close()
            raise
        self._stop = threading.Event()
        self._idle, self._backlog_warned = 0.0, 5
        log.info("live: subscribed to %s; results on %s and %s", self.points_key, self.pose_key, self.result_key)

    def stop(self) -> None:
        """Ask :meth:`run` to return after the frame in hand (from another thread or a signal handler)."""
        self._stop.set()

    def run(self, max_frames: int | None = None, idle_timeout: float | None = None) -> int:
        """Process frames until ``max_frames`` results, ``idle_timeout`` s without a frame, or :meth:`stop`;
        returns the number of results."""
        n0 = len(self.results)
        while not self._stop.is_set() and (max_frames is None or len(self.results) - n0 < max_frames):
            try:
                raw = self._queue.get(timeout=0.1 if idle_timeout is None else min(0.1, idle_timeout))
            except queue.Empty:
                self._idle += 0.1
                if idle_timeout is not None and self._idle >= idle_timeout:
                    break
                continue
            self._idle = 0.0
            backlog = self._queue.qsize()
            if backlog >= 2 * self._backlog_warned and backlog >= 10:  # once per doubling of the backlog
                log.warning("live: %d frames waiting (processing is slower than the stream)", backlog)
                self._backlog_warned = backlog
            elif backlog == 0:
                self._backlog_warned = 5
            self._handle(raw)
        return len(self.results) - n0

    def _handle(self, raw: bytes) -> None:
        try:
            frame = frame_from_cdr(raw, self.ts, where=self.points_key)
        except Exception as e:  # (any undecodable message gets its row; the stream goes on)
            k = self.session.n
            self.session.n += 1  # the frame has its index and its row, like any other
            log.warning("live: frame %d: %s", k, e)
            res = LiveResult(SyncRow(k, float("nan"), status=FrameStatus.UNVERIFIABLE.value,
                                     reason=f"undecodable message: {e}"), IntegrityRow(k), 0.0)
        else:
            res = self.session.push(frame)
        self._publish(res)

    def _publish(self, res: LiveResult) -> None:
        if np.isfinite(res.row.x):
            self._pub_pose.put(pose_cdr(res.row, res.pose_covariance, self.session.origin_world, self.ts))
        self._pub_result.put(string_cdr(result_json(res), self.ts))
        if self._mcap is not None:
            self._mcap.add(res.row, res.verdict, res.points_sensor, res.seconds)
        if self.on_result is not None:
            self.on_result(res)
        res.points_sensor = None  # the results are kept for the outputs: their clouds would grow without bound
        self.results.append(res)

    def close(self) -> None:
        """Finish the MCAP file and leave Zenoh; safe to call twice."""
        if self._mcap is not None:
            self._mcap.close()
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._z is not None:
            self._z.close()
            self._z = None


def publish_frames(frames, cfg: ZenohConfig, rate_hz: float | None = None, frame_id: str = "lidar",
                   wait_s: float = 30.0, key: str | None = None) -> int:
    """Publish frames as CDR PointCloud2 on ``cfg.points_topic`` (a recorded target as a live stream: tests,
    demos); ``rate_hz`` paces them (None: as fast as possible). Waits up to ``wait_s`` for a subscriber to match
    before the first frame (Zenoh keeps nothing for late subscribers); ``key`` overrides the topic's key (or
    items that are ``bytes`` are sent as they are: a fault test). Returns the number published."""
    import zenoh

    ts = _typestore()
    z = zenoh.open(zenoh_config(cfg))
    try:
        pub = z.declare_publisher(key or ros2_key(cfg.domain_id, cfg.points_topic, POINTCLOUD2, ts), **_never_drop())
        t_end = time.monotonic() + wait_s
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.05)
        if not pub.matching_status.matching:
            log.warning("publish: no subscriber on %s after %.0f s; publishing anyway", pub.key_expr, wait_s)
        n = 0
        for f in frames:
            t0 = time.perf_counter()
            pub.put(f if isinstance(f, bytes) else pointcloud2_cdr(f, frame_id, ts))
            n += 1
            if rate_hz:
                time.sleep(max(0.0, 1.0 / rate_hz - (time.perf_counter() - t0)))
        time.sleep(0.2)  # let the last message leave before the session closes
        return n
    finally:
        z.close()
