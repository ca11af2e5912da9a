"""Frame readers/writers: round trips of every format, real files, and every kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.errors import InputError
from lidar_fg.io.frames import FRAME_EXTENSIONS, read_frame, write_frame
from lidar_fg.types import Frame

# LAS stores coordinates as scaled integers (1e-4 m), KITTI .bin as float32.
TOL = {".pcd": 0.0, ".ply": 0.0, ".npz": 0.0, ".bin": 1e-5, ".las": 5.1e-5, ".laz": 5.1e-5}


@pytest.mark.parametrize("ext", FRAME_EXTENSIONS)
def test_round_trip(tmp_path, frame, ext):
    path = write_frame(tmp_path / f"{frame.stamp_ns}{ext}", frame)
    back = read_frame(path)
    assert back.stamp_ns == frame.stamp_ns
    assert back.points.dtype == np.float64 and back.points.shape == frame.points.shape
    np.testing.assert_allclose(back.points, frame.points, atol=TOL[ext], rtol=0)
    np.testing.assert_allclose(back.intensity, frame.intensity, atol=0.5 if ext in (".las", ".laz") else 1e-6)
    if ext != ".bin":  # KITTI .bin holds x y z intensity only
        np.testing.assert_allclose(back.t, frame.t, atol=1e-12)
    if ext in (".pcd", ".ply", ".npz"):
        np.testing.assert_array_equal(back.extra["ring"], frame.extra["ring"])
    assert back.n_invalid == 0


@pytest.mark.parametrize("compressed", [False, True])
def test_pcd_compressed_and_binary_agree(tmp_path, frame, compressed):
    back = read_frame(write_frame(tmp_path / "1.pcd", frame, compressed=compressed))
    np.testing.assert_array_equal(back.points, frame.points)
    np.testing.assert_array_equal(back.t, frame.t)


@pytest.mark.parametrize("ext", [".pcd", ".ply", ".npz", ".bin"])
def test_empty_frame_round_trip(tmp_path, ext):
    empty = Frame(np.zeros((0, 3)), 5, t=np.zeros(0), intensity=np.zeros(0))
    back = read_frame(write_frame(tmp_path / f"5{ext}", empty))
    assert back.is_empty and back.stamp_ns == 5 and back.n_invalid == 0


def test_nan_points_dropped_and_counted(tmp_path, frame, caplog):
    pts = frame.points.copy()
    pts[[3, 10, 11]] = np.nan
    pts[20, 1] = np.inf
    bad = Frame(pts, frame.stamp_ns, t=frame.t, intensity=frame.intensity, extra=frame.extra)
    for ext in (".npz", ".pcd"):
        with caplog.at_level("WARNING"):
            back = read_frame(write_frame(tmp_path / f"7{ext}", bad))
        assert back.n_invalid == 4
        assert len(back) == len(frame) - 4
        keep = np.ones(len(frame), bool)
        keep[[3, 10, 11, 20]] = False
        np.testing.assert_array_equal(back.points, frame.points[keep])
        np.testing.assert_array_equal(back.extra["ring"], frame.extra["ring"][keep])
        assert "dropped 4 of 500 points" in caplog.text


def _truncate(path, keep_fraction=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    return path


@pytest.mark.parametrize(("ext", "compressed"), [(".pcd", False), (".pcd", True), (".ply", False)])
def test_truncated_file_names_file_and_problem(tmp_path, frame, ext, compressed):
    path = _truncate(write_frame(tmp_path / f"9{ext}", frame, compressed=compressed))
    with pytest.raises(InputError, match="truncated") as e:
        read_frame(path)
    assert str(path) in str(e.value)


def test_corrupt_files(tmp_path, frame):
    garbage = tmp_path / "1.pcd"
    garbage.write_text("this is not a point cloud\n")
    with pytest.raises(InputError, match="not a PCD file"):
        read_frame(garbage)
    ply = tmp_path / "2.ply"
    ply.write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputError, match="not a PLY file"):
        read_frame(ply)
    npz = _truncate(write_frame(tmp_path / "3.npz", frame))
    with pytest.raises(InputError, match="corrupt or truncated .npz"):
        read_frame(npz)
    # a zip whose central directory asks for version 10.9 (the fuzz test's find): NotImplementedError in zipfile
    npz = write_frame(tmp_path / "5.npz", frame)
    b = bytearray(npz.read_bytes())
    b[b.find(b"PK\x01\x02") + 6] = 109
    npz.write_bytes(bytes(b))
    with pytest.raises(InputError, match=r"corrupt or truncated .npz \(NotImplementedError"):
        read_frame(npz)
    # per-point fields of shape (N, 1) are read as (N,); 't' or intensity of another shape or not numeric: an error
    # (the fuzz test's finds: t of shape (3, 1) raised a numpy ValueError)
    np.savez(tmp_path / "6.npz", points=np.zeros((3, 3)), t=np.zeros((3, 1)))
    assert read_frame(tmp_path / "6.npz").t.shape == (3,)
    np.savez(tmp_path / "7.npz", points=np.zeros((3, 3)), t=np.zeros((3, 2)))
    with pytest.raises(InputError, match="field 't' must hold one number per point"):
        read_frame(tmp_path / "7.npz")
    np.savez(tmp_path / "8.npz", points=np.zeros((3, 3)), intensity=np.array(["a", "b", "c"]))
    with pytest.raises(InputError, match="field 'intensity' must hold one number per point"):
        read_frame(tmp_path / "8.npz")
    kitti = write_frame(tmp_path / "4.bin", frame)
    kitti.write_bytes(kitti.read_bytes()[:-3])
    with pytest.raises(InputError, match="not a multiple of 16"):
        read_frame(kitti)
    las = _truncate(write_frame(tmp_path / "5.las", frame))
    with pytest.raises(InputError, match="cannot read LAS"):
        read_frame(las)


def test_unknown_extension_and_bad_names(tmp_path, frame):
    with pytest.raises(InputError, match="unknown frame extension '.xyz'"):
        read_frame(tmp_path / "1.xyz")
    with pytest.raises(InputError, match="unknown frame extension"):
        write_frame(tmp_path / "1.txt", frame)
    p = write_frame(tmp_path / "frame_a.npz", frame)
    with pytest.raises(InputError, match="<stamp_ns>"):
        read_frame(p)
    assert read_frame(p, stamp_ns=42).stamp_ns == 42
    with pytest.raises(InputError, match="file not found"):
        read_frame(tmp_path / "123.pcd")


def test_field_length_mismatch_is_an_error():
    with pytest.raises(InputError, match="field 't' has 3 values for 4 points"):
        Frame(np.zeros((4, 3)), 0, t=np.zeros(3))
    with pytest.raises(InputError, match="N x 3"):
        Frame(np.zeros((4, 2)), 0)


def test_select_keeps_fields_aligned():
    f = make_frame(50)
    sub = f.select(f.points[:, 0] > 0)
    assert len(sub) == int((f.points[:, 0] > 0).sum())
    np.testing.assert_array_equal(sub.t, f.t[f.points[:, 0] > 0])


# ------------------------------------------------------------------------------------------ real data
def _header_points(path) -> int:
    for line in path.read_bytes()[:4096].split(b"\n"):
        if line.startswith(b"POINTS"):
            return int(line.split()[1])
        if line.startswith(b"element vertex"):
            return int(line.split()[2])
    raise AssertionError(f"no point count in {path}")


def test_every_real_pcd_and_ply(real_data):
    import open3d as o3d

    files = sorted(real_data.rglob("*.pcd")) + sorted(real_data.rglob("*.ply"))
    assert len(files) >= 20
    for path in files:
        f = read_frame(path, stamp_ns=0)
        assert len(f) + f.n_invalid == _header_points(path), path
        ref = o3d.t.io.read_point_cloud(str(path))  # an independent decoder
        pts = ref.point.positions.numpy().astype(np.float64)
        pts = pts[np.isfinite(pts).all(1)]
        np.testing.assert_array_equal(f.points, pts, err_msg=str(path))
        for name in ref.point:
            if name == "positions":
                continue
            if name == "t":  # qt.pcd writes absolute Unix seconds in 't'
                assert f.t is None and f.extra["t_raw"].min() > 1e9, path
                continue
            got = f.intensity if name in ("intensity", "scalar_intensity") else f.extra[name]
            assert got is not None and len(got) == len(f), (path, name)


def test_real_pjlab_fields(real_data):
    seq = sorted((real_data / "pjlab" / "lidar2imu_top_center_seq").glob("*.pcd"))
    assert len(seq) == 5
    f = read_frame(seq[0], stamp_ns=0)
    assert 70_000 < len(f) < 90_000
    assert f.intensity is not None and set(f.extra) == {"ring", "timestamp"}
    ts = f.extra["timestamp"]
    assert ts.min() > 1.6e9 and 0.05 < ts.max() - ts.min() < 0.15  # absolute Unix seconds over one sweep
    assert f.extra["ring"].max() < 64


def test_real_ouster_npz(real_data):
    path = real_data / "ouster" / "npz" / "OS-1-128_v2.3.0_1024x10_lb_n3_frame1795.npz"
    f = read_frame(path, stamp_ns=0)
    assert len(f) == 107_647
    assert f.intensity is not None  # reflectivity
    assert set(f.extra) >= {"ring", "t_ns"}
