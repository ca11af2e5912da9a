"""Importers: bags written here with rosbags (ROS 1, ROS 2 sqlite3, MCAP) and PCD folders, imported back."""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from lidar_fg.errors import InputError
from lidar_fg.io import import_bag, import_pcd_folder, load_dataset, write_frame
from lidar_fg.io.importers import read_stamp_list, stamp_from_filename
from lidar_fg.io.paths import MARKER
from lidar_fg.types import Frame

REAL = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real").resolve()
PC2 = "sensor_msgs/msg/PointCloud2"
T0 = 1_700_000_000_123_456_789  # ns
DT = 100_000_000  # 10 Hz
# PointField datatypes
I8, U8, I16, U16, I32, U32, F32, F64 = range(1, 9)
_NP = {I8: "i1", U8: "u1", I16: "i2", U16: "u2", I32: "i4", U32: "u4", F32: "f4", F64: "f8"}

# name, offset, datatype; point_step (padding after the last field on purpose)
LAYOUTS = {
    # Velodyne: float s relative 'time', big-endian, padded to 24 bytes
    "velodyne_be": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16),
                     ("time", 18, F32)], 24),
    # Ouster: organised 4 x W, uint32 ns relative 't', intensity and reflectivity, row padding
    "ouster_organised": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("t", 20, U32),
                          ("reflectivity", 24, U16), ("ring", 26, U16)], 32),
    # Hesai: absolute float64 Unix seconds 'timestamp'
    "hesai_abs": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16),
                   ("timestamp", 18, F64)], 26),
    # Livox: uint32 ns relative 'offset_time', uint8 reflectivity
    "livox": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("reflectivity", 12, U8), ("offset_time", 13, U32)], 17),
}  # fmt: skip


def make_cloud(layout: str, stamp_ns: int, n: int = 48, seed: int = 0) -> dict:
    """Random points in the layout; returns the raw bytes and the expected per-point values."""
    fields, step = LAYOUTS[layout]
    big = layout.endswith("_be")
    rng = np.random.default_rng(seed)
    dtype = np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [(">" if big else "<") + _NP[f[2]] for f in fields],
            "offsets": [f[1] for f in fields],
            "itemsize": step,
        }
    )
    a = np.zeros(n, dtype)
    for c in "xyz":
        a[c] = rng.uniform(-30, 30, n).astype(np.float32)
    rel = np.sort(rng.uniform(0, 0.1, n))
    exp = {"t": None, "intensity": None, "extra": {}}
    if "intensity" in a.dtype.names:
        a["intensity"] = rng.uniform(0, 255, n).astype(np.float32)
    if "reflectivity" in a.dtype.names:
        a["reflectivity"] = rng.integers(0, 255, n)
    if "ring" in a.dtype.names:
        a["ring"] = rng.integers(0, 32, n)
        exp["extra"]["ring"] = a["ring"].astype(np.uint16)
    if layout == "velodyne_be":
        a["time"] = rel.astype(np.float32)
        exp["t"] = a["time"].astype(np.float64)
    elif layout == "ouster_organised":
        a["t"] = np.round(rel * 1e9).astype(np.uint32)
        exp["t"] = a["t"].astype(np.float64) * 1e-9
        exp["extra"]["reflectivity"] = a["reflectivity"].astype(np.uint16)
        a["x"][[3, 17, 30]] = np.nan  # invalid returns of an organised cloud
    elif layout == "hesai_abs":
        a["timestamp"] = stamp_ns * 1e-9 + rel
        exp["t"] = np.array([float(Fraction(float(x)) - Fraction(stamp_ns, 10**9)) for x in a["timestamp"]])
    else:
        a["offset_time"] = np.round(rel * 1e9).astype(np.uint32)
        exp["t"] = a["offset_time"].astype(np.float64) * 1e-9
    exp["intensity"] = (a["intensity"] if "intensity" in a.dtype.names else a["reflectivity"]).astype(np.float32)
    exp["xyz"] = np.column_stack([a["x"], a["y"], a["z"]]).astype(np.float64)
    height = 4 if layout == "ouster_organised" else 1
    width = n // height
    row_pad = 8 if height > 1 else 0
    rows = a.tobytes()
    data = b"".join(rows[r * width * step : (r + 1) * width * step] + b"\xee" * row_pad for r in range(height))
    return {
        "fields": fields,
        "step": step,
        "big": big,
        "height": height,
        "width": width,
        "row_step": width * step + row_pad,
        "data": np.frombuffer(data, np.uint8).copy(),
        "exp": exp,
    }


def make_msg(ts, ros1: bool, stamp_ns: int, cloud: dict, data: np.ndarray | None = None):
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id="lidar")
    PointField = T["sensor_msgs/msg/PointField"]
    return T[PC2](
        header=header,
        height=cloud["height"],
        width=cloud["width"],
        fields=[PointField(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt in cloud["fields"]],
        is_bigendian=cloud["big"],
        point_step=cloud["step"],
        row_step=cloud["row_step"],
        data=cloud["data"] if data is None else data,
        is_dense=False,
    )


def write_bag(path: Path, kind: str, topics: dict[str, list], extra_topic: bool = False) -> Path:
    """Write ``{topic: [(stamp_ns, cloud or raw message), ...]}`` as a ROS 1 / ROS 2 sqlite3 / MCAP bag."""
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    if ros1:
        w = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        w = Writer2(path, version=9, storage_plugin=plugin)
    with w:
        for topic, items in topics.items():
            conn = w.add_connection(topic, PC2, typestore=ts)
            for k, (stamp, cloud) in enumerate(items):
                msg = cloud(ts, ros1) if callable(cloud) else make_msg(ts, ros1, stamp, cloud)
                w.write(conn, T0 + k * DT + 5_000_000, ser(msg, PC2))
        if extra_topic:
            conn = w.add_connection("/status", "std_msgs/msg/String", typestore=ts)
            w.write(conn, T0, ser(ts.types["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String"))
    if kind == "mcap":
        return next(path.glob("*.mcap"))  # the MCAP file itself, not its folder
    return path


def frames_of(out: Path) -> list[Frame]:
    return list(load_dataset(out).target)


CASES = [("ros1", "velodyne_be"), ("ros2", "ouster_organised"), ("mcap", "hesai_abs"), ("ros2", "livox")]


@pytest.mark.parametrize(("kind", "layout"), CASES, ids=[f"{k}-{lay}" for k, lay in CASES])
def test_bag_round_trip(tmp_path: Path, kind: str, layout: str, caplog: pytest.LogCaptureFixture) -> None:
    stamps = [T0 + k * DT for k in range(4)]
    clouds = [make_cloud(layout, s, seed=k) for k, s in enumerate(stamps)]
    name = "in.bag" if kind == "ros1" else "in"
    bag = write_bag(tmp_path / name, kind, {"/points": list(zip(stamps, clouds, strict=True))}, extra_topic=True)
    with caplog.at_level(logging.WARNING):
        out = import_bag(bag, tmp_path / "ds", model="livox-mid360" if layout == "livox" else "x", progress=False)
    ds = load_dataset(out)
    rec = ds.target
    assert rec.info.role == "target" and rec.info.rate_hz == pytest.approx(10.0)
    assert rec.info.pattern == ("non_repetitive" if layout == "livox" else "spinning")
    assert rec.info.extra["frame_id"] == "lidar"
    assert ds.meta["source"]["topic"] == "/points"
    assert rec.stamps_ns.tolist() == stamps
    for f, c in zip(rec, clouds, strict=True):
        e = c["exp"]
        ok = np.isfinite(e["xyz"]).all(axis=1)
        assert len(f) == ok.sum()
        np.testing.assert_array_equal(f.points, e["xyz"][ok])
        np.testing.assert_array_equal(f.intensity, e["intensity"][ok])
        np.testing.assert_allclose(f.t, e["t"][ok], rtol=0, atol=1e-9)
        assert f.t.min() >= 0 and f.t.max() <= 0.1 + 1e-6
        for k, v in e["extra"].items():
            np.testing.assert_array_equal(f.extra[k], v[ok])
        assert not {"time", "timestamp", "offset_time"} & set(f.extra)  # converted into t
    if layout == "ouster_organised":
        assert sum("dropped 3 of 48 points" in r.getMessage() for r in caplog.records) == len(stamps)


def test_bag_topic_selection(tmp_path: Path) -> None:
    stamps = [T0 + k * DT for k in range(3)]
    a = [(s, make_cloud("velodyne_be", s, seed=k)) for k, s in enumerate(stamps)]
    b = [(s, make_cloud("livox", s, n=20, seed=k)) for k, s in enumerate(stamps)]
    bag = write_bag(tmp_path / "two.bag", "ros1", {"/front": a, "/top": b}, extra_topic=True)
    with pytest.raises(InputError, match=r"2 PointCloud2 topics.*/front.*/status.*/top") as ei:
        import_bag(bag, tmp_path / "ds", progress=False)
    assert ei.value.path == bag
    with pytest.raises(InputError, match="not sensor_msgs/PointCloud2"):
        import_bag(bag, tmp_path / "ds", topic="/status", progress=False)
    with pytest.raises(InputError, match="topic '/nope' not in bag"):
        import_bag(bag, tmp_path / "ds", topic="/nope", progress=False)
    out = import_bag(bag, tmp_path / "ds", topic="/top", rate_hz=12.5, progress=False)
    f = frames_of(out)
    assert [len(x) for x in f] == [20] * 3 and load_dataset(out).target.info.rate_hz == 12.5


def test_bag_duplicate_stamps(tmp_path: Path) -> None:
    stamps = [T0, T0 + DT, T0 + DT, T0 + 3 * DT]
    bag = write_bag(tmp_path / "dup", "ros2", {"/points": [(s, make_cloud("livox", s, n=8)) for s in stamps]})
    with pytest.raises(InputError, match=r"duplicate header stamp .* in messages 1 and 2") as ei:
        import_bag(bag, tmp_path / "ds", progress=False)
    assert ei.value.path == bag and ei.value.frame == 2
    assert not (tmp_path / "ds").exists()  # fails before writing anything


def test_bag_decreasing_stamps_written_in_order(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    stamps = [T0 + 2 * DT, T0, T0 + DT, T0 + 4 * DT, T0 + 3 * DT]
    clouds = [make_cloud("livox", s, n=8, seed=k) for k, s in enumerate(stamps)]
    bag = write_bag(tmp_path / "dec.bag", "ros1", {"/points": list(zip(stamps, clouds, strict=True))})
    with caplog.at_level(logging.WARNING):
        out = import_bag(bag, tmp_path / "ds", progress=False)
    assert "2 of 5 messages have a header stamp earlier" in caplog.text
    rec = load_dataset(out).target
    assert rec.stamps_ns.tolist() == sorted(stamps)
    by_stamp = dict(zip(stamps, clouds, strict=True))
    for f in rec:
        np.testing.assert_array_equal(f.points, by_stamp[f.stamp_ns]["exp"]["xyz"])


def test_bag_undecodable_message(tmp_path: Path) -> None:
    stamps = [T0 + k * DT for k in range(3)]
    good = make_cloud("livox", T0, n=8)

    def short(ts, ros1):  # data shorter than height x row_step
        return make_msg(ts, ros1, stamps[1], good, data=good["data"][:-5])

    bag = write_bag(tmp_path / "bad", "ros2", {"/points": [(stamps[0], good), (stamps[1], short), (stamps[2], good)]})
    with pytest.raises(InputError, match=r"topic '/points', message 1: data holds 131 bytes") as ei:
        import_bag(bag, tmp_path / "ds", progress=False)
    assert ei.value.path == bag and ei.value.frame == 1
    assert not (tmp_path / "ds").exists()  # partial output removed


def test_stamp_from_filename() -> None:
    assert stamp_from_filename("64_1673403880898440686.pcd") == 1673403880898440686
    assert stamp_from_filename("1673403880898440.pcd") == 1673403880898440000  # 16 digits: us
    assert stamp_from_filename("1673403880.898440686.pcd") == 1673403880898440686
    assert stamp_from_filename("1673403880.5.pcd") == 1673403880500000000
    utc = datetime(2021, 10, 26, 16, 21, 29, tzinfo=UTC).timestamp()
    assert stamp_from_filename("2021-10-26-16-21-29-868.pcd") == int(utc) * 10**9 + 868_000_000
    utc = datetime(2022, 2, 15, 17, 45, 7, tzinfo=UTC).timestamp()
    assert stamp_from_filename("top-2022-02-15-17-45-07-750.pcd") == int(utc) * 10**9 + 750_000_000
    assert stamp_from_filename("scan_0001.pcd") is None


def test_pcd_folder_synthetic(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    src = tmp_path / "src"
    stamps = [T0 + k * DT for k in range(3)]
    for s in reversed(stamps):  # written out of order; imported in stamp order
        extra = {"time": np.linspace(0, 0.09, 30)}
        write_frame(src / f"lidar_{s}.pcd", Frame(rng.normal(size=(30, 3)), 0, intensity=np.arange(30), extra=extra))
    (src / "README.txt").write_text("ignored")
    out = import_pcd_folder(src, tmp_path / "ds", progress=False, frame_format="pcd")
    rec = load_dataset(out).target
    assert rec.stamps_ns.tolist() == stamps and rec.info.rate_hz == pytest.approx(10.0)
    f = rec[0]
    np.testing.assert_allclose(f.t, np.linspace(0, 0.09, 30), atol=1e-12)
    np.testing.assert_array_equal(f.intensity, np.arange(30))
    # absolute per-point times: stamp from the field, t relative to it
    src2 = tmp_path / "src2"
    t_abs = 1_650_000_000.25 + np.linspace(0, 0.1, 30)
    write_frame(src2 / "scan.ply", Frame(rng.normal(size=(30, 3)), 0, extra={"timestamp": t_abs}))
    out2 = import_pcd_folder(src2, tmp_path / "ds2", progress=False)
    f2 = load_dataset(out2).target[0]
    assert f2.stamp_ns == 1_650_000_000_250_000_000
    np.testing.assert_allclose(f2.t, np.linspace(0, 0.1, 30), atol=1e-6)
    with pytest.raises(InputError, match="per-point .time. holds relative times"):
        import_pcd_folder(src, tmp_path / "ds3", stamp_from="field", progress=False)
    # no stamp anywhere: the error names the file
    src3 = tmp_path / "src3"
    write_frame(src3 / "scan_0001.pcd", Frame(rng.normal(size=(5, 3)), 0))
    with pytest.raises(InputError, match="no stamp") as ei:
        import_pcd_folder(src3, tmp_path / "ds4", progress=False)
    assert ei.value.path == src3 / "scan_0001.pcd"
    with pytest.raises(InputError, match="no stamp in the file name"):
        import_pcd_folder(src3, tmp_path / "ds4", stamp_from="name", progress=False)
    # duplicate stamps: one name in ns, one in <sec>.<frac>
    src4 = tmp_path / "src4"
    for name in ("1673403880898440686.pcd", "1673403880.898440686.pcd"):
        write_frame(src4 / name, Frame(rng.normal(size=(5, 3)), 0))
    with pytest.raises(InputError, match="duplicate stamp 1673403880898440686 ns"):
        import_pcd_folder(src4, tmp_path / "ds5", progress=False)


def test_kitti_folder_stamps_from_timestamps_txt(tmp_path: Path) -> None:
    """KITTI raw: velodyne_points/data/0000000000.bin ... with velodyne_points/timestamps.txt (local date-times,
    read as UTC, one line per file in name order); the names hold no stamp, so auto takes the list."""
    rng = np.random.default_rng(5)
    data = tmp_path / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data"
    for k in range(3):
        pts = rng.normal(scale=10.0, size=(40, 4)).astype(np.float32)
        data.mkdir(parents=True, exist_ok=True)
        pts.tofile(data / f"{k:010d}.bin")
    lines = ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.067888424", "2011-09-26 13:02:26.171768000"]
    (data.parent / "timestamps.txt").write_text("\n".join(lines) + "\n")
    t0 = int(datetime(2011, 9, 26, 13, 2, 25, tzinfo=UTC).timestamp()) * 1_000_000_000
    expect = [t0 + 964389445, t0 + 1_067888424, t0 + 1_171768000]
    for how in ("auto", "list"):
        out = import_pcd_folder(data, tmp_path / f"ds_{how}", stamp_from=how, progress=False)
        rec = load_dataset(out).target
        assert rec.stamps_ns.tolist() == expect
        assert len(rec[1].points) == 40
    meta = json.loads((tmp_path / "ds_auto" / "dataset.json").read_text())
    assert meta["source"]["stamp_from"] == "list"
    (data.parent / "timestamps.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(InputError, match="2 stamps for 3 frame files"):
        import_pcd_folder(data, tmp_path / "ds_short", progress=False)
    (data.parent / "timestamps.txt").write_text("\n".join([lines[0], "", "soon", lines[2]]) + "\n")
    with pytest.raises(InputError, match="line 3: 'soon' is no stamp"):  # the file's own line number
        import_pcd_folder(data, tmp_path / "ds_bad", progress=False)
    (data.parent / "timestamps.txt").write_text("1317365234123456\n1317365234.5\n1317365234623456789\n")
    assert read_stamp_list(data.parent / "timestamps.txt", 3) == [  # the file-name rules: 16 digits are us
        1317365234123456000, 1317365234500000000, 1317365234623456789]
    (data.parent / "timestamps.txt").unlink()
    with pytest.raises(InputError, match="no stamp list"):
        import_pcd_folder(data, tmp_path / "ds_none", stamp_from="list", progress=False)


@pytest.fixture
def real() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real recordings not present at {REAL}")
    return REAL


def test_pcd_folder_pjlab(real: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    src = real / "pjlab" / "lidar2imu_top_center_seq"
    files = sorted(src.glob("*.pcd"))
    assert len(files) == 5
    with caplog.at_level(logging.WARNING):
        out = import_pcd_folder(src, tmp_path / "ds", model="pandar64", progress=False)
    # the names are local time (UTC+8) of the sweep end; the per-point Unix times win, with a warning
    assert caplog.text.count("using the field") == 5
    rec = load_dataset(out).target
    assert len(rec) == 5 and rec.info.rate_hz == pytest.approx(10.0, rel=0.01)
    names = np.array([stamp_from_filename(p.name) for p in files])
    gap = (names - rec.stamps_ns) * 1e-9
    np.testing.assert_allclose(gap, 8 * 3600 + 0.1, atol=0.002)
    for f in rec:
        assert 80_000 < len(f) < 82_000 and f.n_invalid == 0
        assert f.t.min() == pytest.approx(0, abs=1e-6) and 0.09 < f.t.max() < 0.11
        assert {"ring"} <= set(f.extra) and "timestamp" not in f.extra and f.intensity is not None
    # stamp_from="name": name stamps; the times (8 h away) stay raw in extra, no t
    out = import_pcd_folder(src, tmp_path / "ds_name", stamp_from="name", progress=False)
    rec = load_dataset(out).target
    assert rec.stamps_ns.tolist() == names.tolist()
    f = rec[0]
    assert f.t is None and f.extra["timestamp"].min() > 1.6e9


def test_pcd_folder_nebula(real: Path, tmp_path: Path) -> None:
    src = real / "nebula"
    files = sorted(src.glob("*.pcd"))
    out = import_pcd_folder(src, tmp_path / "ds", rate_hz=10.0, progress=False)
    rec = load_dataset(out).target
    expected = sorted((int(p.stem.rsplit("_", 1)[1]), p) for p in files)
    assert rec.stamps_ns.tolist() == [s for s, _ in expected]
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["source"]["files"] == len(files) == 12
    for f, (_, p) in zip(rec, expected, strict=True):
        header = p.read_bytes()[:400].decode("ascii", "replace")
        n = int(header.split("POINTS ")[1].split()[0])
        assert len(f) + f.n_invalid == n
        if p.name.startswith("vlp16"):  # uint32 'time_stamp' ns relative
            assert f.t is not None and f.t.min() >= 0 and f.t.max() < 0.11
            assert f.intensity is not None and "channel" in f.extra


def test_bad_arguments_fail_before_reading(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "ok.bag", "ros1", {"/points": [(T0, make_cloud("livox", T0, n=8))]})
    with pytest.raises(InputError, match="needs a surveyed T_world_sensor"):
        import_bag(bag, tmp_path / "ds", role="reference", progress=False)
    with pytest.raises(InputError, match="unknown frame format"):
        import_bag(bag, tmp_path / "ds", frame_format="xyz", progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(InputError, match="not empty"):
        import_bag(bag, tmp_path / "full", progress=False)
    with pytest.raises(InputError, match="overwrite deletes only a previous output of `lidar-fg import`"):
        import_bag(bag, tmp_path / "full", overwrite=True, progress=False)  # not an import's output: kept
    assert (tmp_path / "full" / "x").is_file()
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    kw = {"scanner": "ref", "role": "reference", "T_world_sensor": T, "clock": "gnss", "frame_format": "pcd"}
    import_bag(bag, tmp_path / "ds2", progress=False)
    out = import_bag(bag, tmp_path / "ds2", overwrite=True, progress=True, **kw)  # a previous import: replaced
    info = load_dataset(out).reference.info
    np.testing.assert_array_equal(info.T_world_sensor, T)
    assert info.clock == "gnss" and info.rate_hz == 10.0  # one frame: default rate
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "dataset.json", "ref"]
    assert len(list((out / "ref" / "frames").glob("*.pcd"))) == 1
