"""Importers: ROS bags (``sensor_msgs/PointCloud2``) and folders of PCD/PLY/KITTI ``.bin`` files into dataset folders.

Both write one scanner with :class:`~lidar_fg.io.dataset.DatasetWriter` (``docs/formats.md``) and build
frames with the reader conventions of :mod:`lidar_fg.io.frames`: points with NaN/inf coordinates or time
are dropped and counted in ``Frame.n_invalid``; ``intensity`` is taken from ``intensity`` (else
``reflectivity``, ...); every other per-point field is kept in ``Frame.extra``.

Per-point time
--------------
The first field present among :data:`TIME_FIELDS` becomes ``Frame.t`` (seconds relative to the frame
stamp; the raw field is not kept). Its meaning is inferred from its values and type, because drivers
disagree:

* integers above 1e14 are absolute Unix time, in ns (above 1e17) else in us;
* other integers are ns relative to the stamp (Ouster ``t``, Livox ``offset_time``, nebula ``time_stamp``);
  a field named ``t_ns`` is always ns;
* floats above 1e9 (2001) are absolute Unix seconds, above 1e17 ns (Hesai ``timestamp``, PJLab PCDs);
* other floats are seconds relative to the stamp (Velodyne ``time``) when all are within 10 s,
  else ns relative (an Ouster ``t`` that went through a float).

Absolute times more than :data:`SAME_CLOCK_S` away from the stamp are on another clock (another epoch,
or a local-time stamp): they are not converted; a warning is logged and the raw field stays in ``extra``.

Stamps
------
Bags: the stamp is ``header.stamp``. Messages are numbered 0, 1, ... in bag (receive) order on the
topic; errors name that index. Duplicate header stamps are an error (two frames cannot share a frame file
name). Decreasing header stamps (out-of-order receipt) are *not* an error: the frames are written in
stamp order and the count of out-of-order messages is logged as a warning, because the header stamp,
not the receive order, is what the dataset contract stores.

PCD/PLY/``.bin`` folders: see :func:`import_pcd_folder` (stamps from file names, per-point times, or a stamp list
such as KITTI's ``timestamps.txt``, :func:`read_stamp_list`).
"""

from __future__ import annotations

import logging
import math
import re
import shutil
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.io.dataset import DatasetWriter
from lidar_fg.io.frames import FRAME_EXTENSIONS, frame_from_fields, read_frame
from lidar_fg.io.paths import check_name, check_output
from lidar_fg.progress import progress as progress_bar
from lidar_fg.types import Frame, ScannerInfo

log = logging.getLogger(__name__)

__all__ = ["TIME_FIELDS", "decode_pointcloud2", "import_bag", "import_pcd_folder", "stamp_from_filename"]

TIME_FIELDS = ("t", "time", "timestamp", "time_stamp", "offset_time", "t_ns", "t_raw")
SAME_CLOCK_S = 2.0  # absolute per-point times farther than this from the stamp are on another clock
POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
_PC2_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_LIVOX_MODELS = ("livox", "avia", "mid-", "mid40", "mid70", "mid360", "horizon", "tele", "hap")
_CACHE_POINTS = 5_000_000  # PCD import keeps up to this many points read while deriving stamps
_ABS_INT = 1e14  # integer times above this are absolute (us; above _ABS_NS: ns)
_ABS_NS = 1e17  # times above this are absolute ns (1973 onwards)
_ABS_FLOAT_S = 1e9  # float times above this are absolute Unix seconds (2001 onwards)
_REL_FLOAT_S = 10.0  # relative float times up to this are seconds, larger ones ns


# ----------------------------------------------------------------------------------------------- time
def _time_kind(v: np.ndarray, name: str) -> tuple[bool, int]:
    """Classify per-point times (module docstring): ``(absolute, ns per unit)``."""
    finite = v[np.isfinite(v)] if v.dtype.kind == "f" else v
    big = float(np.max(np.abs(finite.astype(np.float64)))) if len(finite) else 0.0
    if v.dtype.kind in "iu":
        if name == "t_ns" or big <= _ABS_INT:
            return False, 1
        return True, 1 if big > _ABS_NS else 1000
    if big > _ABS_NS:
        return True, 1
    if big > _ABS_FLOAT_S:
        return True, 1_000_000_000
    return False, 1_000_000_000 if big <= _REL_FLOAT_S else 1


def _first_column(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values)
    return v.reshape(len(v), -1)[:, 0] if v.ndim != 1 else v


def _time_to_relative(values: np.ndarray, name: str, stamp_ns: int) -> tuple[np.ndarray | None, str]:
    """Per-point times -> seconds relative to ``stamp_ns``; ``(None, why)`` when on another clock."""
    v = _first_column(values)
    absolute, unit = _time_kind(v, name)
    unit_name = {1: "ns", 1000: "us", 1_000_000_000: "s"}[unit]
    if not absolute:
        return v.astype(np.float64) * (unit * 1e-9), f"relative {unit_name}"
    if v.dtype.kind in "iu":
        t = (v.astype(np.int64) * unit - stamp_ns).astype(np.float64) * 1e-9
    elif unit == 1:
        t = (v.astype(np.float64) - stamp_ns) * 1e-9
    else:  # subtract whole seconds first: keeps the float64 resolution of the field
        sec = stamp_ns // 1_000_000_000
        t = (v.astype(np.float64) - sec) - (stamp_ns - sec * 1_000_000_000) * 1e-9
    lo = float(np.nanmin(t)) if len(t) else 0.0
    if abs(lo) > SAME_CLOCK_S:
        return None, f"absolute {unit_name}, {lo:+.3f} s from the stamp (another clock)"
    return t, f"absolute {unit_name}"


def _absolute_min_ns(values: np.ndarray, name: str) -> int | None:
    """The earliest of absolute per-point times in ns; None when the times are relative."""
    v = _first_column(values)
    v = v[np.isfinite(v)] if v.dtype.kind == "f" else v
    if len(v) == 0:
        return None
    absolute, unit = _time_kind(v, name)
    if not absolute:
        return None
    if v.dtype.kind in "iu":
        return int(v.min()) * unit
    lo = float(v.min())
    if unit == 1:
        return round(lo)
    sec = math.floor(lo)
    return sec * 1_000_000_000 + round((lo - sec) * 1e9)


def _time_field(names: Iterable[str]) -> str | None:
    names = set(names)
    return next((n for n in TIME_FIELDS if n in names), None)


def _build_frame(where: Path, xyz: np.ndarray, fields: dict[str, np.ndarray], stamp_ns: int, label: str) -> Frame:
    """Convert the time field to ``t`` and build the frame with the reader conventions."""
    fields = dict(fields)
    name = _time_field(fields)
    if name is not None:
        t, kind = _time_to_relative(fields[name], name, stamp_ns)
        if t is None:
            log.warning("%s: %s: per-point '%s' is %s; kept in extra, no 't'", where, label, name, kind)
            if name == "t":  # never leave absolute times under the contract's name
                fields["t_raw"] = fields.pop("t")
        else:
            del fields[name]
            fields["t"] = t
    return frame_from_fields(where, xyz, fields, stamp_ns)


# ----------------------------------------------------------------------------------------------- PointCloud2
def decode_pointcloud2(msg: object) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Decode a ``sensor_msgs/PointCloud2`` into ``(xyz (N, 3) float64, {field: (N,) or (N, count)})``.

    Honours ``fields`` (name, offset, datatype, count), ``point_step``, ``row_step``, ``is_bigendian`` and
    ``height`` x ``width`` (organised clouds are flattened row by row). Raises ValueError on a bad layout.
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    n = height * width
    order = ">" if msg.is_bigendian else "<"
    names: list[str] = []
    formats: list[np.dtype] = []
    offsets: list[int] = []
    for f in msg.fields:
        if f.datatype not in _PC2_TYPES:
            raise ValueError(f"field '{f.name}' has unknown datatype {f.datatype}")
        if not f.name or f.name in names or f.name.startswith("_"):
            continue  # padding or a repeated name
        base = np.dtype(order + _PC2_TYPES[f.datatype])
        fmt = base if f.count <= 1 else np.dtype((base, (int(f.count),)))
        if f.offset < 0 or f.offset + fmt.itemsize > point_step:
            raise ValueError(
                f"field '{f.name}' (offset {f.offset}, {fmt.itemsize} bytes) exceeds point_step {point_step}"
            )
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    if n == 0:
        return np.zeros((0, 3)), {}
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"no x y z fields (fields: {' '.join(names) or 'none'})")
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} < width {width} x point_step {point_step}")
    buf = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if len(buf) < height * row_step:
        raise ValueError(
            f"data holds {len(buf)} bytes, height {height} x row_step {row_step} needs {height * row_step}"
        )
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    if row_step == width * point_step:
        rows = buf[: n * point_step]
    else:
        rows = np.ascontiguousarray(buf[: height * row_step].reshape(height, row_step)[:, : width * point_step])
    a = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    xyz = np.column_stack([a["x"], a["y"], a["z"]]).astype(np.float64)
    fields = {k: a[k].astype(a[k].dtype.newbyteorder("=")) for k in names if k not in ("x", "y", "z")}
    return xyz, fields


def frame_from_pointcloud2(msg: object, where: Path, label: str) -> Frame:
    """A decoded ``sensor_msgs/PointCloud2`` -> :class:`Frame`: the header stamp, per-point times converted as
    :func:`import_bag` does (``docs/formats.md``). ValueError names ``label`` on a bad layout."""
    s = stamp_ns(msg)
    try:
        xyz, fields = decode_pointcloud2(msg)
    except ValueError as e:
        raise ValueError(f"{label}: {e}") from None
    return _build_frame(where, xyz, fields, s, label)


def bag_kind(bag: Path) -> str:
    if bag.is_dir():
        return "mcap" if any(bag.glob("*.mcap")) else "ros2"
    return {".bag": "ros1", ".mcap": "mcap", ".db3": "ros2"}.get(bag.suffix.lower(), "unknown")


def open_bag(bag: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise InputError("bag not found", bag)
    kind = bag_kind(bag)
    if kind == "unknown":
        raise InputError("not a bag: expected a ROS 1 .bag, a ROS 2 bag folder, a .db3 or an .mcap file", bag)
    store = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.LATEST)
    try:
        reader = AnyReader([bag], default_typestore=store)
        reader.open()
    except Exception as e:  # rosbags raises its own error types and plain OS/YAML errors for bad bags
        raise InputError(f"cannot open bag ({type(e).__name__}: {e})", bag) from None
    return reader


def select_topic(reader, bag: Path, topic: str | None) -> str:
    topics = reader.topics
    clouds = sorted(name for name, info in topics.items() if info.msgtype in POINTCLOUD2)
    listing = ", ".join(f"{name} ({info.msgtype}, {info.msgcount} msgs)" for name, info in sorted(topics.items()))
    if topic is None:
        if len(clouds) == 1:
            return clouds[0]
        what = "no sensor_msgs/PointCloud2 topic" if not clouds else f"{len(clouds)} PointCloud2 topics; pass topic"
        raise InputError(f"{what} (topics: {listing or 'none'})", bag)
    if topic not in topics:
        raise InputError(f"topic '{topic}' not in bag (topics: {listing or 'none'})", bag)
    if topics[topic].msgtype not in POINTCLOUD2:
        raise InputError(f"topic '{topic}' is {topics[topic].msgtype}, not sensor_msgs/PointCloud2", bag)
    return topic


def bag_messages(reader, bag: Path, topic: str) -> Iterator[tuple[int, object]]:
    """(message index, deserialised message) in bag order; decode failures name bag, topic and index."""
    conns = [c for c in reader.connections if c.topic == topic]
    for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        try:
            yield i, reader.deserialize(raw, conn.msgtype)
        except Exception as e:
            raise InputError(
                f"topic '{topic}', message {i}: cannot deserialise ({type(e).__name__}: {e})", bag, i
            ) from None


def stamp_ns(msg: object) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _infer_rate(stamps_ns: list[int], default: float = 10.0) -> float:
    if len(stamps_ns) < 2:
        log.warning("fewer than 2 frames: rate_hz set to %.1f", default)
        return default
    dt = float(np.median(np.diff(np.sort(np.asarray(stamps_ns, dtype=np.int64))))) * 1e-9
    return 1.0 / dt


def _infer_pattern(model: str, field_names: Iterable[str]) -> str:
    m = model.lower()
    if any(k in m for k in _LIVOX_MODELS) or "offset_time" in set(field_names):
        return "non_repetitive"
    return "spinning"


def _preflight(src: Path, out: Path, overwrite: bool, frame_format: str, info: dict) -> None:
    """Fail on bad arguments before reading any data (the checks DatasetWriter and ScannerInfo repeat)."""
    if "." + frame_format.lstrip(".").lower() not in FRAME_EXTENSIONS:
        raise InputError(f"unknown frame format {frame_format!r} (known: {', '.join(FRAME_EXTENSIONS)})")
    check_name(info["name"], "scanner name (--scanner)")
    check_output(out, "import", sources=(src,), overwrite=overwrite)
    rate = 10.0 if info["rate_hz"] is None else info["rate_hz"]
    ScannerInfo(**{**info, "pattern": info["pattern"] or "spinning", "rate_hz": rate})


def import_bag(
    bag: Path,
    out: Path,
    topic: str | None = None,
    scanner: str = "target",
    role: str = "target",
    model: str = "unknown",
    pattern: str | None = None,
    rate_hz: float | None = None,
    T_world_sensor: np.ndarray | None = None,
    clock: str = "ntp",
    frame_format: str = "npz",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Import the ``sensor_msgs/PointCloud2`` messages of a bag into a dataset folder; return ``out``.

    ``bag`` is a ROS 1 ``.bag``, a ROS 2 bag folder (sqlite3 or MCAP), a ``.db3`` or an ``.mcap`` file.
    ``topic`` defaults to the only PointCloud2 topic (an error lists the topics otherwise). ``pattern``
    defaults to ``non_repetitive`` for Livox models or clouds with ``offset_time``, else ``spinning``;
    ``rate_hz`` to the inverse median stamp spacing. Frames are stamped with ``header.stamp`` and written
    in stamp order (see the module docstring for duplicate/decreasing stamps and per-point time).
    """
    bag, out = Path(bag), Path(out)
    args = {"name": scanner, "role": role, "model": model, "pattern": pattern, "rate_hz": rate_hz}
    _preflight(bag, out, overwrite, frame_format, {**args, "T_world_sensor": T_world_sensor, "clock": clock})
    reader = open_bag(bag)
    try:
        topic = select_topic(reader, bag, topic)
        stamps, info = scan_cloud_topic(reader, bag, topic, ScannerInfo(
            name=scanner, role=role, model=model, pattern="spinning" if pattern is None else pattern,
            rate_hz=10.0 if rate_hz is None else rate_hz, T_world_sensor=T_world_sensor, clock=clock),
            pattern is None, rate_hz is None, progress)
        meta = {"source": {"path": str(bag), "format": bag_kind(bag), "topic": topic, "messages": len(stamps)}}
        writer = DatasetWriter(out, name=out.name, meta=meta, frame_format=frame_format, overwrite=overwrite,
                               command="import", sources=(bag,))
        try:
            write_cloud_topic(reader, bag, topic, writer, info, stamps, progress)
            writer.close()
        except BaseException:
            shutil.rmtree(out, ignore_errors=True)
            raise
    finally:
        reader.close()
    return out


def scan_cloud_topic(reader, bag: Path, topic: str, info: ScannerInfo, infer_pattern: bool, infer_rate: bool,
                     progress: bool = True) -> tuple[list[int], ScannerInfo]:
    """Pass 1 over a PointCloud2 topic: its header stamps (so that a bad bag fails before anything is written) and
    ``info`` completed with the inferred pattern and rate and the topic's ``frame_id``."""
    total = reader.topics[topic].msgcount
    stamps: list[int] = []
    first: dict[int, int] = {}
    field_names: set[str] = set()
    frame_id = ""
    for i, msg in progress_bar(bag_messages(reader, bag, topic), total, f"stamps {topic}", progress):
        s = stamp_ns(msg)
        if s in first:
            raise InputError(f"topic '{topic}': duplicate header stamp {s} ns in messages {first[s]} and {i}", bag, i)
        first[s] = i
        stamps.append(s)
        if i == 0:
            field_names = {f.name for f in msg.fields}
            frame_id = msg.header.frame_id
    if not stamps:
        raise InputError(f"topic '{topic}' has no messages", bag)
    n_back = sum(1 for a, b in zip(stamps, stamps[1:], strict=False) if b < a)
    if n_back:
        log.warning("%s: topic '%s': %d of %d messages have a header stamp earlier than the previous one; frames are "
                    "written in stamp order", bag, topic, n_back, len(stamps))
    info = ScannerInfo(
        name=info.name, role=info.role, model=info.model,
        pattern=_infer_pattern(info.model, field_names) if infer_pattern else info.pattern,
        rate_hz=_infer_rate(stamps) if infer_rate else info.rate_hz, T_world_sensor=info.T_world_sensor,
        clock=info.clock, gnss_lever_arm=info.gnss_lever_arm,
        extra={**info.extra, **({"frame_id": frame_id} if frame_id else {})},
    )
    return stamps, info


def write_cloud_topic(reader, bag: Path, topic: str, writer: DatasetWriter, info: ScannerInfo, stamps: list[int],
                      progress: bool = True) -> None:
    """Pass 2: the topic's messages as the frames of scanner ``info`` (added to ``writer``), in stamp order."""
    writer.add_scanner(info)
    order = sorted(stamps)
    k = 0
    pending: dict[int, Frame] = {}  # out-of-order frames waiting for earlier stamps
    for i, msg in progress_bar(bag_messages(reader, bag, topic), len(stamps), f"import {topic}", progress):
        try:
            f = frame_from_pointcloud2(msg, bag, f"topic '{topic}', message {i}")
        except ValueError as e:
            raise InputError(str(e), bag, i) from None
        pending[f.stamp_ns] = f
        while k < len(order) and order[k] in pending:
            frame = pending.pop(order[k])
            frame.index = k
            writer.write_frame(info.name, frame)
            k += 1
    if k != len(order):  # a message that decoded in pass 1 did not in pass 2: never a silent loss
        raise InputError(f"topic '{topic}': {len(order) - k} of {len(order)} frames were not written", bag)
    log.info("%s: imported %d frames of '%s' as scanner '%s'", bag, len(stamps), topic, info.name)


# ----------------------------------------------------------------------------------------------- PCD folders
_NS_NAME = re.compile(r"(?<!\d)(\d{16,})(?!\d)")
_SEC_NAME = re.compile(r"(?<![\d.])(\d{9,10})\.(\d{1,9})(?![\d])")
_DATETIME_NAME = re.compile(
    r"(?<!\d)(\d{4})[-_]?(\d{2})[-_]?(\d{2})[-_T ](\d{2})[-_:]?(\d{2})[-_:]?(\d{2})(?:[-_.,](\d{1,9}))?(?!\d)"
)


def stamp_from_filename(name: str) -> int | None:
    """The stamp in ns a file name encodes, or None.

    Recognised, first match wins: the last integer group of >= 16 digits (ns; 16 digits are read as us),
    e.g. nebula ``64_1673403880898440686.pcd``; ``<sec>.<fraction>`` (pcl_ros ``bag_to_pcd``);
    a date-time ``YYYY-MM-DD-hh-mm-ss[-fff]`` anywhere in the name, e.g. ``top-2022-02-15-17-45-07-750.pcd``
    (the fraction's digits are a decimal fraction of the second). Date-times are treated as **UTC**: names
    carry no time zone, so a local-time name is off by the zone offset (PJLab names are UTC+8).
    """
    stem = Path(name).stem if Path(name).suffix.lower() in (".pcd", ".ply") else name
    groups = _NS_NAME.findall(stem)
    if groups:
        g = groups[-1]
        return int(g) * 1000 if len(g) == 16 else int(g)
    m = _SEC_NAME.search(stem)
    if m:
        return int(m.group(1)) * 1_000_000_000 + int(m.group(2).ljust(9, "0"))
    m = _DATETIME_NAME.search(stem)
    if m:
        y, mo, d, h, mi, s = (int(x) for x in m.groups()[:6])
        try:
            dt = datetime(y, mo, d, h, mi, s, tzinfo=UTC)
        except ValueError:
            return None
        frac = m.group(7) or ""
        return int(dt.timestamp()) * 1_000_000_000 + int(frac.ljust(9, "0")[:9] or 0)
    return None


#: frame files a folder import reads
FOLDER_EXTENSIONS = (".pcd", ".ply", ".bin")
#: where a folder import's stamps come from (:func:`import_pcd_folder`)
STAMP_FROM = ("auto", "name", "field", "list")
#: stamp lists looked for beside the frame files, and one folder up from a folder named ``data`` (KITTI raw:
#: ``velodyne_points/timestamps.txt`` for ``velodyne_points/data/*.bin``)
STAMP_LISTS = ("timestamps.txt",)


def find_stamp_list(folder: Path) -> Path | None:
    """The stamp list (:data:`STAMP_LISTS`) in ``folder``, or in its parent when the folder is KITTI's ``data``;
    None when there is none."""
    for d in (folder, folder.parent) if folder.name == "data" else (folder,):
        for name in STAMP_LISTS:
            if (d / name).is_file():
                return d / name
    return None


def _stamp_line(line: str) -> int | None:
    """ns of one stamp-list line, the whole line one stamp by the file-name rules (:func:`stamp_from_filename`):
    integer ns (16 digits: us), Unix ``<sec>.<fraction>``, or a date-time such as KITTI's ``YYYY-MM-DD hh:mm:ss.f``
    (read as UTC)."""
    line = line.strip()
    if any(rule.fullmatch(line) for rule in (_NS_NAME, _SEC_NAME, _DATETIME_NAME)):
        return stamp_from_filename(line)
    return None


def read_stamp_list(path: Path, n_files: int) -> list[int]:
    """Frame stamps (ns) from a list file, one line per frame file in name order (KITTI ``timestamps.txt``:
    ``2011-09-26 13:02:25.964389445``, the instant the scanner faced forward, read as UTC like date-time file
    names). The line count must equal ``n_files``; a line that is no stamp is an error naming its number."""
    lines = [(i, x) for i, x in enumerate(Path(path).read_text(errors="replace").splitlines(), 1) if x.strip()]
    if len(lines) != n_files:
        raise InputError(f"{len(lines)} stamps for {n_files} frame files (one line per file, in name order)", path)
    out = []
    for i, line in lines:
        ns = _stamp_line(line)
        if ns is None:
            raise InputError(f"line {i}: {line.strip()[:40]!r} is no stamp (date-time, Unix s, or ns)", path)
        out.append(ns)
    return out


def _pcd_stamp(path: Path, frame: Frame | None, stamp_from: str) -> int:
    """Stamp of one PCD/PLY file per ``stamp_from`` (frame read with stamp 0, or None for names only)."""
    by_name = stamp_from_filename(path.name)
    if stamp_from == "name":
        if by_name is None:
            raise InputError("no stamp in the file name (integer ns, <sec>.<frac> or a date-time)", path)
        return by_name
    assert frame is not None
    name = _time_field({**frame.extra, **({"t": frame.t} if frame.t is not None else {})})
    values = None if name is None else (frame.t if name == "t" else frame.extra[name])
    by_field = None if values is None else _absolute_min_ns(values, name)
    if stamp_from == "field":
        if by_field is None:
            what = f"per-point '{name}' holds relative times" if name else "no per-point time field"
            raise InputError(f"cannot take the stamp from a field: {what} (fields: {sorted(frame.extra)})", path)
        return by_field
    if by_name is not None and (by_field is None or abs(by_field - by_name) <= SAME_CLOCK_S * 1e9):
        return by_name
    if by_field is not None:
        if by_name is not None:
            log.warning(
                "%s: file-name stamp is %+.3f s from the per-point '%s' times (time zone?); using the field",
                path,
                (by_name - by_field) * 1e-9,
                name,
            )
        return by_field
    raise InputError(
        "no stamp: the file name holds none (integer ns, <sec>.<frac> or a date-time) and no per-point "
        f"absolute time field (looked for {', '.join(TIME_FIELDS)})",
        path,
    )


def _restamp(path: Path, frame: Frame, stamp_ns: int) -> Frame:
    """Re-stamp a frame read with stamp 0; absolute per-point times become ``t`` relative to the stamp."""
    fields: dict[str, np.ndarray] = dict(frame.extra)
    if frame.t is not None:
        fields["t"] = frame.t
    if frame.intensity is not None:
        fields["intensity"] = frame.intensity
    new = _build_frame(path, frame.points, fields, stamp_ns, path.name)
    new.n_invalid += frame.n_invalid
    return new


def import_pcd_folder(
    folder: Path,
    out: Path,
    scanner: str = "target",
    role: str = "target",
    model: str = "unknown",
    pattern: str | None = None,
    rate_hz: float | None = None,
    T_world_sensor: np.ndarray | None = None,
    clock: str = "ntp",
    frame_format: str = "npz",
    overwrite: bool = False,
    progress: bool = True,
    stamp_from: str = "auto",
) -> Path:
    """Import a folder of ``.pcd``/``.ply``/KITTI ``.bin`` files (one frame each) into a dataset folder; return
    ``out``.

    ``stamp_from``:
      * ``"name"``: the stamp the file name encodes (:func:`stamp_from_filename`);
      * ``"field"``: the earliest per-point absolute time (e.g. PJLab ``timestamp``, Unix s);
      * ``"list"``: a stamp list beside the files, or one folder up from KITTI's ``data`` (``timestamps.txt``,
        :func:`read_stamp_list`), one line per file in name order;
      * ``"auto"`` (default): the list when there is one and no file name holds a stamp (KITTI's
        ``0000000000.bin``); else the name, unless the file's absolute per-point times disagree with it by more
        than :data:`SAME_CLOCK_S` (a local-time name: PJLab names are UTC+8 and mark the sweep end) or the
        name has none; then the field, with a warning.
    Absolute per-point times become ``t`` relative to the stamp; relative ones are converted per the module
    docstring. Other files in the folder are ignored. Files with duplicate stamps are an error.
    """
    folder, out = Path(folder), Path(out)
    if stamp_from not in STAMP_FROM:
        raise InputError(f"stamp_from must be one of {', '.join(STAMP_FROM)}, got {stamp_from!r}")
    if not folder.is_dir():
        raise InputError("folder not found", folder)
    args = {"name": scanner, "role": role, "model": model, "pattern": pattern, "rate_hz": rate_hz}
    _preflight(folder, out, overwrite, frame_format, {**args, "T_world_sensor": T_world_sensor, "clock": clock})
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FOLDER_EXTENSIONS)
    if not files:
        raise InputError(f"no {', '.join(FOLDER_EXTENSIONS)} files", folder)
    stamp_list = find_stamp_list(folder) if stamp_from in ("auto", "list") else None
    if stamp_from == "list" and stamp_list is None:
        raise InputError(f"no stamp list ({', '.join(STAMP_LISTS)}) here (or one folder up from KITTI's data)",
                         folder)
    if stamp_from == "auto" and stamp_list is not None and all(stamp_from_filename(p.name) is None for p in files):
        stamp_from = "list"
    listed = read_stamp_list(stamp_list, len(files)) if stamp_from == "list" else None
    # pass 1: stamps (reading the points unless they come from names only); keep what fits in the cache
    cache: dict[Path, Frame] = {}
    held = 0
    stamped: list[tuple[int, Path]] = []
    field_names: set[str] = set()
    for i, p in enumerate(progress_bar(files, len(files), "stamps", progress and stamp_from not in ("name", "list"))):
        frame = None if stamp_from in ("name", "list") else read_frame(p, 0)
        stamped.append((listed[i] if listed is not None else _pcd_stamp(p, frame, stamp_from), p))
        if frame is not None:
            field_names |= set(frame.extra)
            if held + len(frame) <= _CACHE_POINTS:
                cache[p] = frame
                held += len(frame)
    stamped.sort()
    for (s0, p0), (s1, p1) in zip(stamped, stamped[1:], strict=False):
        if s0 == s1:
            raise InputError(f"duplicate stamp {s0} ns: '{p0.name}' and '{p1.name}'", p1)
    stamps = [s for s, _ in stamped]
    info = ScannerInfo(
        name=scanner,
        role=role,
        model=model,
        pattern=pattern or _infer_pattern(model, field_names),
        rate_hz=rate_hz if rate_hz is not None else _infer_rate(stamps),
        T_world_sensor=T_world_sensor,
        clock=clock,
    )
    meta = {"source": {"path": str(folder), "format": "pcd folder", "files": len(files), "stamp_from": stamp_from,
                       **({"stamp_list": str(stamp_list)} if listed is not None else {})}}
    writer = DatasetWriter(out, name=out.name, meta=meta, frame_format=frame_format, overwrite=overwrite,
                           command="import", sources=(folder,))
    try:
        writer.add_scanner(info)
        for k, (s, p) in enumerate(progress_bar(stamped, len(stamped), f"import {folder.name}", progress)):
            raw = cache.pop(p, None) or read_frame(p, 0)
            frame = _restamp(p, raw, s)
            frame.index = k
            writer.write_frame(scanner, frame)
        writer.close()
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    log.info("%s: imported %d frames into %s", folder, len(stamped), out)
    return out
