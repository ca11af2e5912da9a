"""Results as MCAP for Foxglove: per target frame its estimated pose, its points and its verdict.

    with McapResults("results.mcap", target="target") as m:
        m.add(row, verdict, points_sensor)          # a sync.csv row, an integrity.csv row, (N, 3) sensor points

Channels (JSON messages; Foxglove's schemas by name, ``jsonschema`` encoding, so Foxglove shows them as it shows
its own types):

| topic | schema | what |
|---|---|---|
| ``/lidar_fg/<target>/pose`` | ``foxglove.PoseInFrame`` | the estimated sensor pose |
| ``/lidar_fg/<target>/points`` | ``foxglove.PointCloud`` | the frame's points (float32, sensor frame) at that pose |
| ``/lidar_fg/<target>/result`` | ``lidar_fg.FrameResult`` | the sync.csv and integrity.csv rows of the frame |

Poses are in the frame ``map``: the world frame (the dataset's CRS) moved to the reference scanner's position,
``origin_world`` (kept in each result message), so that float32 points keep millimetres. Log times are the
frames' estimated reference times (their stamps where there is no estimate).
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.io.outputs import IntegrityRow, SyncRow

MAP_FRAME = "map"
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
SCHEMAS = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    },
    "foxglove.PointCloud": {
        "title": "foxglove.PointCloud", "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE, "point_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "lidar_fg.FrameResult": {
        "title": "lidar_fg.FrameResult", "type": "object",
        "properties": {"sync": {"type": "object"}, "integrity": {"type": "object"}, "origin_world": {"type": "array"},
                       "latency_s": {"type": "number"}},
    },
}
FLOAT32 = 7  # foxglove.NumericType


def _time(t: float) -> dict:
    ns = int(round(t * 1e9)) if math.isfinite(t) else 0
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def finite_json(d: dict) -> dict:
    """JSON has no NaN: non-finite numbers become null."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


class McapResults:
    """Writes one MCAP file of results, frame by frame (see the module docstring)."""

    def __init__(self, path: str | Path, target: str = "target", origin_world: np.ndarray | None = None):
        from mcap.writer import Writer  # imported here: only this writer needs it

        self.path = Path(path)
        if self.path.is_dir():
            raise InputError("is a folder, not an .mcap file name", self.path)
        if not self.path.parent.is_dir():
            raise InputError("the folder to write the .mcap file into does not exist", self.path.parent)
        self.origin_world = np.zeros(3) if origin_world is None else np.asarray(origin_world, float)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise InputError(f"cannot write ({e.strerror})", self.path) from None
        try:
            self._w = Writer(self._file)
            self._w.start(profile="", library="lidar_fg")
            self._channel = {}
            for kind, schema in (("pose", "foxglove.PoseInFrame"), ("points", "foxglove.PointCloud"),
                                 ("result", "lidar_fg.FrameResult")):
                sid = self._w.register_schema(name=schema, encoding="jsonschema",
                                              data=json.dumps(SCHEMAS[schema]).encode())
                self._channel[kind] = self._w.register_channel(topic=f"/lidar_fg/{target}/{kind}",
                                                               message_encoding="json", schema_id=sid)
        except BaseException:
            self._file.close()
            raise
        self.n = 0

    def add(self, row: SyncRow, verdict: IntegrityRow | None = None, points_sensor: np.ndarray | None = None,
            latency_s: float = float("nan")) -> None:
        t = row.t_est if math.isfinite(row.t_est) else row.stamp
        log_ns = int(round(t * 1e9)) if math.isfinite(t) else 0
        ts = _time(t)
        result = {"sync": finite_json(asdict(row)), "integrity": finite_json(asdict(verdict)) if verdict else None,
                  "origin_world": self.origin_world.tolist(), "latency_s": latency_s if math.isfinite(latency_s)
                  else None}
        self._put("result", result, log_ns)
        xyz = np.array([row.x, row.y, row.z]) - self.origin_world
        q = [row.qx, row.qy, row.qz, row.qw]
        if np.all(np.isfinite(xyz)) and np.all(np.isfinite(q)):
            pose = {"position": dict(zip("xyz", xyz.tolist(), strict=True)),
                    "orientation": dict(zip("xyzw", q, strict=True))}
            self._put("pose", {"timestamp": ts, "frame_id": MAP_FRAME, "pose": pose}, log_ns)
            if points_sensor is not None and len(points_sensor):
                data = np.ascontiguousarray(points_sensor, dtype="<f4").tobytes()
                fields = [{"name": n, "offset": 4 * i, "type": FLOAT32} for i, n in enumerate("xyz")]
                self._put("points", {"timestamp": ts, "frame_id": MAP_FRAME, "pose": pose, "point_stride": 12,
                                     "fields": fields, "data": base64.b64encode(data).decode()}, log_ns)
        self.n += 1

    def _put(self, kind: str, msg: dict, log_ns: int) -> None:
        self._w.add_message(self._channel[kind], log_time=log_ns, publish_time=log_ns, data=json.dumps(msg).encode())

    def close(self) -> None:
        if self._file.closed:
            return
        self._w.finish()
        self._file.close()

    def __enter__(self) -> McapResults:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_mcap(path: str | Path, rows, verdicts=None, points=None, target: str = "target",
               origin_world: np.ndarray | None = None) -> Path:
    """A whole run's results as one MCAP file: ``rows`` (sync.csv rows), ``verdicts`` (integrity.csv rows, or None)
    and ``points`` (per frame (N, 3) sensor points, or None), frame by frame (:class:`McapResults`)."""
    with McapResults(path, target, origin_world) as m:
        for k, row in enumerate(rows):
            m.add(row, None if verdicts is None else verdicts[k], None if points is None else points[k])
    return Path(path)
