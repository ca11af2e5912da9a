"""Live use (lidar_fg.live): a target pushed frame by frame gives the online sync's rows and the batch tests'
verdicts; over Zenoh on loopback, CDR PointCloud2 in, one result per message out (a garbage message included);
results written as MCAP."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.cli import main
from lidar_fg.integrity import DetectConfig, detect
from lidar_fg.integrity.detect import decide, gather_evidence
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.outputs import read_integrity_csv, read_sync_csv
from lidar_fg.live import LiveSession
from lidar_fg.live.zenoh_ros2 import (
    ZenohBridge,
    ZenohConfig,
    frame_from_cdr,
    pointcloud2_cdr,
    publish_frames,
    string_from_cdr,
    zenoh_config,
)
from lidar_fg.sim import simulate
from lidar_fg.sync import synchronise

TREE = (6, 12)  # attacked target frames [start, end)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A 12-frame rooftop recording with a fake tree in frames 6-11, its online sync and nulls fitted on it."""
    ds_path = simulate("rooftop", tmp_path_factory.mktemp("live") / "ds", frames=12, seed=1,
                       attacks=[f"tree:start={TREE[0]},end={TREE[1]},distance=12"], progress=False)
    ds = load_dataset(ds_path)
    online = synchronise(ds, "online")
    cfg = DetectConfig(mode="online")
    cal = detect(ds, cfg, sync_run=online).calibration
    return ds, online, cfg, cal


@pytest.fixture(scope="module")
def pushed(case):
    ds, _, cfg, cal = case
    session = LiveSession(ds, cfg, calibration=cal)
    return session, [session.push(f) for f in ds.target]


def test_pushed_frames_give_the_online_rows_and_the_batch_verdicts(case, pushed):
    ds, online, cfg, cal = case
    _, results = pushed
    assert [r.row.frame for r in results] == list(range(len(ds.target)))
    for live, batch in zip(results, online.rows, strict=True):
        assert live.row.status == batch.status
        assert live.row.offset == pytest.approx(batch.offset, abs=1e-12)
        assert live.row.offset_sigma == pytest.approx(batch.offset_sigma, abs=1e-12)
        assert (live.row.x, live.row.y, live.row.z) == pytest.approx((batch.x, batch.y, batch.z), abs=1e-9)
    # the same spatial tests with the same nulls on the same evidence as a batch run
    rows, _, _ = decide(gather_evidence(online, cfg.integrity), None, None, cal, cfg.integrity, online.origin_world)
    assert [r.verdict.verdict for r in results] == [r.verdict for r in rows]
    assert [r.verdict.p_value for r in results] == pytest.approx([r.p_value for r in rows], nan_ok=True)
    truth = ds.truth().attack_frames()["attack"]
    tree = np.array([a == "tree" for a in truth])
    spoofed = np.array([r.verdict.verdict == "spoofed" for r in results])
    assert tree.sum() >= 5
    assert spoofed[tree].mean() >= 0.9  # the design target (99 %) on 6 frames: docs/live.md gives the measured value


def test_zenoh_loopback_one_result_per_message_and_mcap(case, pushed, tmp_path):
    import zenoh
    from mcap.reader import make_reader

    ds, _, cfg, cal = case
    _, direct = pushed
    port = _free_port()
    session = LiveSession(ds, cfg, calibration=cal)
    bridge = ZenohBridge(session, ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]), mcap=tmp_path / "r.mcap")
    received: list[dict] = []
    listener = zenoh.open(zenoh_config(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"])))
    listener.declare_subscriber(bridge.result_key, lambda s: received.append(json.loads(string_from_cdr(
        s.payload.to_bytes()))))
    frames = [ds.target[k] for k in range(len(ds.target))]
    bad = len(frames) - 1
    frames.insert(bad, b"not a point cloud")  # a garbage message: its own row, the stream goes on
    t = threading.Thread(target=publish_frames, args=(frames, ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"])))
    t.start()
    n = bridge.run(max_frames=len(frames), idle_timeout=60)
    t.join()
    bridge.close()
    for _ in range(50):  # the last results may still be on their way to the listener
        if len(received) >= len(frames):
            break
        time.sleep(0.1)
    listener.close()
    assert n == len(frames) == len(ds.target) + 1
    rows = [r.row for r in bridge.results]
    assert [r.frame for r in rows] == list(range(len(frames)))
    assert rows[bad].status == "unverifiable" and "undecodable" in rows[bad].reason
    assert bridge.results[bad].verdict.verdict == "unverifiable"
    # float32 points on the wire: the same estimates to well below a microsecond (measured: 1.2e-7 s at most)
    assert [r.status for r in rows[:bad]] == [r.row.status for r in direct[:bad]]
    assert np.max(np.abs([a.offset - b.row.offset for a, b in zip(rows[:bad], direct, strict=False)])) < 1e-6
    # the frame after the garbage is estimated (its index counts the garbage: the frame-indexed windows such as the
    # persistence filter's shift by one, so it is not identical to the direct push)
    assert np.isfinite(rows[-1].offset) and rows[-1].stamp == direct[-1].row.stamp
    assert len(received) == len(frames)
    assert [m["sync"]["frame"] for m in received] == list(range(len(frames)))
    with open(tmp_path / "r.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    assert counts == {"/lidar_fg/target/result": len(frames), "/lidar_fg/target/pose": len(ds.target),
                      "/lidar_fg/target/points": len(ds.target)}
    assert {s.name for s in summary.schemas.values()} == {"foxglove.PoseInFrame", "foxglove.PointCloud",
                                                          "lidar_fg.FrameResult"}


def test_pointcloud2_cdr_round_trip():
    f = make_frame(300, stamp_ns=1_714_272_935_518_994_123)
    g = frame_from_cdr(pointcloud2_cdr(f, "lidar"))
    assert g.stamp_ns == f.stamp_ns
    np.testing.assert_allclose(g.points, f.points, atol=1e-5 * np.abs(f.points).max())
    np.testing.assert_allclose(g.t, f.t, atol=1e-6)
    with pytest.raises(ValueError, match="not a CDR"):
        frame_from_cdr(b"\x00\x01\x00\x00garbage")


def test_cli_live_and_publish(case, tmp_path, capsys):
    ds, *_ = case
    port = _free_port()
    out = tmp_path / "live"

    # `live` builds the reference model before it subscribes: the publisher waits for it
    frames = [ds.target[k] for k in range(4)]
    t = threading.Thread(target=publish_frames, args=(frames, ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"])),
                         kwargs={"wait_s": 300})
    t.start()
    code = main(["live", str(ds.root), "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}", "--frames", "4",
                 "--idle-timeout", "60", "--quiet"])
    t.join()
    assert code == 0
    assert "4 frames" in capsys.readouterr().out
    sync = read_sync_csv(out / "sync.csv")
    assert list(sync["frame"]) == [0, 1, 2, 3]
    assert list(read_integrity_csv(out / "integrity.csv")["verdict"]) == ["unverifiable"] * 4  # no calibration
    assert (out / "results.mcap").stat().st_size > 0
    assert Path(out / "detect_config.json").is_file()


def test_sync_and_detect_write_mcap(case, tmp_path):
    from mcap.reader import make_reader

    ds, *_ = case
    out = tmp_path / "sync"
    assert main(["sync", str(ds.root), "--out", str(out), "--mode", "online", "--mcap", "--quiet"]) == 0
    with open(out / "results.mcap", "rb") as f:
        reader = make_reader(f)
        results = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/lidar_fg/target/result"])]
    with open(out / "results.mcap", "rb") as f:
        clouds = list(make_reader(f).iter_messages(topics=["/lidar_fg/target/points"]))
    rows = read_sync_csv(out / "sync.csv")
    assert len(clouds) == len(rows["frame"])  # the frames' points as registered, one cloud per frame
    assert [r["sync"]["frame"] for r in results] == list(rows["frame"])
    assert [r["sync"]["offset"] for r in results] == pytest.approx(list(rows["offset"]), abs=1e-12)
    assert all(r["integrity"] is None for r in results)
    from lidar_fg.io.paths import read_marker

    assert "results.mcap" in read_marker(out)["files"]  # in the run's manifest with its other outputs


def test_a_failing_first_frame_gets_its_row_and_the_stream_starts_on_the_next(case, monkeypatch):
    from lidar_fg.sync import OnlineStream

    ds, online, cfg, cal = case
    real_push, calls = OnlineStream.push, {"n": 0}

    def push_failing_once(self, frame):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("indeterminate system (injected)")
        return real_push(self, frame)

    monkeypatch.setattr(OnlineStream, "push", push_failing_once)
    session = LiveSession(ds, cfg, calibration=cal)
    results = [session.push(ds.target[k]) for k in range(4)]
    assert [r.row.frame for r in results] == [0, 1, 2, 3]
    assert results[0].row.status == "unverifiable" and "injected" in results[0].row.reason
    assert all(np.isfinite(r.row.offset) for r in results[1:])  # a stream started again from frame 1
    truth = np.asarray(ds.truth().frames["offset_true"])[1:4]
    err = np.abs(np.array([r.row.offset for r in results[1:]]) - truth)
    assert np.all(err <= 3 * np.array([r.row.offset_sigma for r in results[1:]]))  # the sigma covers the error


def test_pose_covariance_goes_to_the_map_axes():
    from scipy.spatial.transform import Rotation

    from lidar_fg.io.outputs import SyncRow
    from lidar_fg.live.zenoh_ros2 import POSE, _typestore, pose_cdr

    q = Rotation.from_euler("z", 90, degrees=True).as_quat()  # the sensor's x axis along the map's y axis
    row = SyncRow(0, 1.0, t_est=1.5, x=10.0, y=20.0, z=1.0, qx=q[0], qy=q[1], qz=q[2], qw=q[3])
    cov = np.diag([1e-4, 2e-4, 3e-4, 0.04, 0.09, 0.16])  # [rot, trans] in the sensor frame
    msg = _typestore().deserialize_cdr(pose_cdr(row, cov, np.array([10.0, 20.0, 0.0])), POSE)
    C = np.asarray(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(C), [0.09, 0.04, 0.16, 2e-4, 1e-4, 3e-4], atol=1e-12)
    assert (msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z) == (0.0, 0.0, 1.0)
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 1 and msg.header.stamp.nanosec == 500_000_000
