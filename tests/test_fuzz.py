"""Issue 14, item 5: property-based tests of the readers and of both estimation modes, and a brief fuzz of the
frame, CSV and bag readers: any input either reads into a valid value or fails with ``InputError`` naming the
file; nothing else escapes, nothing is silently made up."""

from __future__ import annotations

import contextlib
import io
import os

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidar_fg.errors import InputError
from lidar_fg.io.frames import read_frame, write_frame
from lidar_fg.io.nav import read_ahrs_csv, read_gnss_csv
from lidar_fg.io.outputs import read_sync_csv
from lidar_fg.types import Frame

# brief in the suite; LIDAR_FG_FUZZ_EXAMPLES=1000 for a longer search
FUZZ = settings(max_examples=int(os.environ.get("LIDAR_FG_FUZZ_EXAMPLES", 40)), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
STAMP = 1_700_000_000_000_000_000
coords = hnp.arrays(np.float64, st.tuples(st.integers(0, 40), st.just(3)),
                    elements=st.floats(-1e4, 1e4, allow_nan=False, width=32))


def _check_frame(f: Frame) -> None:
    """What every reader promises of a frame it returns."""
    assert f.points.ndim == 2 and f.points.shape[1] == 3
    assert np.isfinite(f.points).all()
    for a in (f.t, f.intensity):
        assert a is None or len(a) == len(f.points)
    if f.t is not None:
        assert np.isfinite(f.t).all()


@FUZZ
@given(points=coords, ext=st.sampled_from([".npz", ".pcd", ".ply", ".bin"]), with_t=st.booleans())
def test_frames_round_trip(tmp_path, points, ext, with_t):
    n = len(points)
    t = np.linspace(0.0, 0.1, n) if with_t and ext != ".bin" else None
    frame = Frame(points, STAMP, "s", t=t, intensity=np.arange(n, dtype=np.float32))
    path = write_frame(tmp_path / f"{STAMP}{ext}", frame)
    back = read_frame(path)
    _check_frame(back)
    np.testing.assert_allclose(back.points, points, rtol=1e-6, atol=1e-3)
    assert back.stamp_ns == STAMP
    if t is not None:
        np.testing.assert_allclose(back.t, t, atol=1e-6)


def _valid_bytes(tmp_path, ext: str) -> bytes:
    rng = np.random.default_rng(0)
    frame = Frame(rng.normal(size=(30, 3)) * 10, STAMP, "s", t=np.linspace(0, 0.1, 30),
                  intensity=rng.uniform(0, 255, 30).astype(np.float32))
    return write_frame(tmp_path / f"seed{ext}", frame).read_bytes()


@FUZZ
@given(ext=st.sampled_from([".pcd", ".ply", ".npz", ".bin"]), data=st.data())
def test_mutated_frame_files_read_or_fail_with_input_error(tmp_path, ext, data):
    raw = bytearray(_valid_bytes(tmp_path, ext))
    how = data.draw(st.sampled_from(["truncate", "flip", "garbage", "ascii_header"]))
    if how == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif how == "flip":
        for i in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            raw[i] ^= data.draw(st.integers(1, 255))
    elif how == "garbage":
        raw = bytearray(data.draw(st.binary(max_size=400)))
    else:  # a text file that looks like the format's header, then nonsense
        head = {".pcd": b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\nHEIGHT 1\n"
                        b"POINTS 100\nDATA ascii\n", ".ply": b"ply\nformat ascii 1.0\nelement vertex 100\n"
                        b"property float x\nproperty float y\nproperty float z\nend_header\n"}.get(ext, b"")
        raw = bytearray(head + data.draw(st.text(max_size=200)).encode())
    path = tmp_path / f"{STAMP}{ext}"
    path.write_bytes(bytes(raw))
    try:
        f = read_frame(path)
    except InputError as e:
        assert str(path) in str(e)
        return
    _check_frame(f)
    if how == "ascii_header" and ext in (".pcd", ".ply"):  # 100 announced points, none given
        assert len(f.points) == 0 or not np.all(f.points == 0), "made-up points at the origin"


def test_non_ascii_comments_are_fine_but_not_field_names(tmp_path):
    pcd = write_frame(tmp_path / f"{STAMP}.pcd", Frame(np.ones((20, 3)), STAMP, "s"))
    pcd.write_bytes("# Messung Straße\n".encode() + pcd.read_bytes())  # a binary PCD: read without Open3D
    assert len(read_frame(pcd).points) == 20
    ply = write_frame(tmp_path / f"{STAMP}.ply", Frame(np.ones((20, 3)), STAMP, "s"))
    ply.write_bytes(ply.read_bytes().replace(b"property double x", "property double \u00e9".encode(), 1))
    with pytest.raises(InputError, match="not ASCII"):
        read_frame(ply)


@FUZZ
@given(extra=st.dictionaries(st.sampled_from(["points", "t", "intensity", "x"]),
                             hnp.arrays(st.sampled_from([np.float64, np.int32, np.bool_]),
                                        hnp.array_shapes(max_dims=3, max_side=5)), min_size=1))
def test_npz_with_any_arrays_reads_or_fails_with_input_error(tmp_path, extra):
    buf = io.BytesIO()
    np.savez(buf, **extra)
    path = tmp_path / f"{STAMP}.npz"
    path.write_bytes(buf.getvalue())
    with contextlib.suppress(InputError):
        _check_frame(read_frame(path))


@FUZZ
@given(text=st.text(alphabet="0123456789.,-+eE naNif\n#", max_size=300),
       reader=st.sampled_from(["gnss", "ahrs", "sync"]))
def test_csv_readers_read_or_fail_with_input_error(tmp_path, text, reader):
    header = {"gnss": "t,x,y,z,sigma\n", "ahrs": "t,roll,pitch,yaw,sigma\n",
              "sync": "frame,stamp,t_est,offset,offset_sigma,ref_frame,similarity,x,y,z,qx,qy,qz,qw,status\n"}
    path = tmp_path / f"{reader}.csv"
    path.write_text(header[reader] + text)
    fn = {"gnss": read_gnss_csv, "ahrs": read_ahrs_csv, "sync": read_sync_csv}[reader]
    try:
        fn(path)
    except InputError as e:
        assert str(path) in str(e)


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_mutated_bags_import_or_fail_with_input_error(tmp_path, kind):
    from test_import import T0, make_cloud, write_bag

    from lidar_fg.io import import_bag

    bag = write_bag(tmp_path / f"seed_{kind}", kind, {"/points": [(T0 + k, make_cloud("livox", T0)) for k in range(3)]})
    raw = bag.read_bytes()
    rng = np.random.default_rng(1)
    for trial in range(12):
        data = bytearray(raw[: int(rng.integers(len(raw) // 3, len(raw)))] if trial % 2 else raw)
        for i in rng.integers(0, len(data), 6):
            data[i] ^= int(rng.integers(1, 256))
        bad = tmp_path / f"bad{trial}{bag.suffix}"
        bad.write_bytes(bytes(data))
        with contextlib.suppress(InputError):  # anything else escaping fails the test
            import_bag(bad, tmp_path / f"out{trial}")


# ------------------------------------------------------------------------------------- estimation modes
@settings(max_examples=6, deadline=None)
@given(drop=st.lists(st.integers(0, 59), max_size=25), lose=st.sampled_from(["map", "time", "odom", "all"]),
       motion=st.sampled_from(["walk", "car", "fixed"]))
def test_both_modes_give_one_estimate_per_frame_whatever_is_missing(drop, lose, motion):
    """Frames that lost their map registration, time match, odometry or everything still get exactly one
    estimate each, in order, with a finite offset and a positive sigma; no exception escapes either mode."""
    from lidar_fg.estimation import OnlineSynchronizer, Smoother
    from lidar_fg.sim.synthetic import SyntheticConfig, make_sequence

    seq = make_sequence(SyntheticConfig(motion=motion, n_frames=60, seed=3))
    for k in set(drop):
        m = seq.frames[k]
        if lose in ("map", "all"):
            m.T_map_sensor = m.map_information = None
        if lose in ("time", "all"):
            m.offset_peak = m.offset_sigma = None
            m.offset_informative = False
        if lose in ("odom", "all"):
            m.T_prev_curr = m.odom_information = None
        if lose == "all":
            m.rig_observations = []
            m.problem = "an empty frame"
    offline = Smoother(nav=seq.nav).run(seq.frames).frames
    sync = OnlineSynchronizer(nav=seq.nav)
    online = [sync.push_target(m) for m in seq.frames]
    for est in (offline, online):
        assert [e.frame for e in est] == list(range(60))
        assert all(np.isfinite(e.offset) for e in est)
        assert all(e.offset_sigma > 0 for e in est if np.isfinite(e.offset_sigma))
        for k in set(drop) if lose == "all" else ():
            assert est[k].status.value != "ok" and "empty frame" in est[k].reason
