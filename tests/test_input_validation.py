"""Issue 14, item 1 (scanner metadata): a bad transform, rate or lever arm in ``scanner.json`` is an
``InputError`` naming the file (exit code 2), raised when the dataset is opened, never a traceback or a run
that ends with a silently wrong answer."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.cli import main
from lidar_fg.errors import InputError
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.types import ScannerInfo, check_transform


def _dataset(root):
    with DatasetWriter(root, name="validation") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target", gnss_lever_arm=np.array([0.0, 0.0, 0.3])))
        for k in range(2):
            w.write_frame("ref", make_frame(50, stamp_ns=10**9 + k * 10**8, seed=k))
            w.write_frame("tgt", make_frame(50, stamp_ns=10**9 + k * 10**8, seed=k + 3))
    return root


def _scaled(T: list[list[float]], k: float) -> list[list[float]]:
    """The rotation block times ``k`` (the issue's reference rotation x 2)."""
    A = np.array(T)
    A[:3, :3] *= k
    return A.tolist()


def _rot_z(deg: float) -> list[list[float]]:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return [[c, -s, 0, 5.0], [s, c, 0, 2.0], [0, 0, 1, 1.0], [0, 0, 0, 1]]


@pytest.mark.parametrize(
    ("scanner", "key", "value", "message"),
    [
        ("ref", "T_world_sensor", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 2, 3, 4]], "bottom row must be"),
        ("ref", "T_world_sensor", _scaled(_rot_z(30), 2.0), "not a rotation"),
        ("ref", "T_world_sensor", [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "must be numbers"),
        ("ref", "T_world_sensor", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "must be a 4x4 matrix"),
        ("ref", "T_world_sensor", [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rotation"),
        ("ref", "rate_hz", "fast", "rate_hz must be a number"),
        ("ref", "rate_hz", -10, "rate_hz must be a finite number > 0"),
        ("tgt", "gnss_lever_arm", [0.1, 0.2], "gnss_lever_arm must be 3 finite numbers"),
        ("tgt", "gnss_lever_arm", ["a", 0, 0], "gnss_lever_arm must be numbers"),
    ],
)
def test_bad_scanner_metadata_is_an_input_error_naming_the_file(tmp_path, capsys, scanner, key, value, message):
    root = _dataset(tmp_path / "ds")
    path = root / scanner / "scanner.json"
    d = json.loads(path.read_text())
    d[key] = value
    path.write_text(json.dumps(d))
    with pytest.raises(InputError, match=message) as e:
        load_dataset(root)
    assert str(path) in str(e.value)
    assert main(["sync", str(root), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert message.split(" (")[0] in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_rotations_printed_with_few_decimals_are_accepted():
    T = np.round(np.array(_rot_z(37.0)), 6)
    np.testing.assert_array_equal(check_transform(T), T)


@pytest.mark.parametrize("command", ["sync", "detect"])
def test_an_empty_frames_folder_is_an_input_error_not_a_numpy_error(tmp_path, capsys, command):
    root = _dataset(tmp_path / "ds")
    for p in (root / "tgt" / "frames").iterdir():
        p.unlink()
    assert main([command, str(root), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "target scanner 'tgt' has no frames" in capsys.readouterr().err


def test_stamps_that_are_not_nanoseconds_are_an_input_error(tmp_path, capsys):
    root = tmp_path / "ds"
    with DatasetWriter(root, name="ms") as w:  # file names in milliseconds: frames 100 ns apart at 10 Hz
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target"))
        for k in range(4):
            w.write_frame("ref", make_frame(50, stamp_ns=10**9 + k * 10**8, seed=k))
            w.write_frame("tgt", make_frame(50, stamp_ns=1_714_272_935_518 + k * 100, seed=k + 3))
    assert main(["sync", str(root), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "target scanner 'tgt': frames are 1e-07 s apart" in err and "integer nanoseconds" in err


def test_a_stamp_beyond_int64_is_an_input_error(tmp_path, capsys):
    root = _dataset(tmp_path / "ds")
    first = sorted((root / "tgt" / "frames").iterdir())[-1]
    first.rename(first.with_name(f"{2**63}{first.suffix}"))
    assert main(["info", str(root)]) == 2
    assert "beyond int64 nanoseconds" in capsys.readouterr().err


def test_a_frame_name_with_a_unicode_digit_is_an_input_error(tmp_path, capsys):
    root = _dataset(tmp_path / "ds")
    (root / "tgt" / "frames" / "1²3.npz").write_bytes(b"")
    assert main(["info", str(root)]) == 2
    assert "integer nanoseconds" in capsys.readouterr().err


def test_a_corrupt_frame_file_error_names_file_and_frame_index(tmp_path):
    root = _dataset(tmp_path / "ds")
    second = sorted((root / "tgt" / "frames").iterdir())[1]
    second.write_bytes(b"not an npz")
    ds = load_dataset(root)
    with pytest.raises(InputError, match=r"1100000000\.npz: frame 1: ") as e:
        ds.target[1]
    assert e.value.frame == 1


def test_what_runs_but_deserves_a_look_is_reported(tmp_path, caplog):
    from lidar_fg.io.nav import write_gnss_csv
    from lidar_fg.sync import check_inputs
    from lidar_fg.types import GnssSeries

    root = tmp_path / "ds"
    with DatasetWriter(root, name="odd") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("ref2", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target"))
        for k in range(4):
            for name in ("ref", "ref2"):
                w.write_frame(name, make_frame(50, stamp_ns=10**9 + k * 10**8, seed=k))
            w.write_frame("tgt", make_frame(50, stamp_ns=3600 * 10**9 + k * 10**8, seed=k + 3))  # an hour later
    t = 3600.0 + 0.1 * np.arange(4)
    write_gnss_csv(root / "tgt" / "gnss.csv", GnssSeries(t, np.tile([50_000.0, 0.0, 0.0], (4, 1)), np.full(4, 0.02)))
    with caplog.at_level("INFO"):
        report = check_inputs(load_dataset(root))
    assert report["target_frames_within_reference_span"] == 0.0 and report["references"] == 2
    assert report["target_span_s"][0] == pytest.approx(3600.0) and report["reference_span_s"][1] == pytest.approx(1.3)
    assert report["gnss_median_distance_to_reference_m"] == pytest.approx(50_000.0)
    text = caplog.text
    assert "2 reference scanners" in text and "all in the map frame of the first, 'ref'" in text
    assert "0 % of the target's frames lie within the reference's time span" in text
    assert "GNSS fixes lie 50000 m (median) from the reference 'ref' (the nearest)" in text


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("gnss.csv", "t,x,y,z,sigma\n1.0,0,0,0,-0.02\n1.1,0,0,0,0.02\n", "GNSS sigma \\(m\\) -0.02 in data row 1"),
        ("gnss.csv", "t,x,y,z,sigma\n1.0,0,0,0,0.02\n1.1,0,0,0,nan\n", "GNSS sigma \\(m\\) nan in data row 2"),
        ("gnss.csv", b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "not a text CSV file"),
        ("ahrs.csv", "stamp,roll,pitch,yaw,sigma\n1.0,0,0,nan,1\n", "yaw nan deg in data row 1"),
        ("ahrs.csv", "stamp,roll,pitch,yaw,sigma\n1.0,0,0,1e12,1\n", "yaw 1000000000000.0 deg in data row 1"),
        ("ahrs.csv", "stamp,roll,pitch,yaw,sigma\n1.0,0,0,10,0\n", "AHRS sigma \\(deg\\) 0.0 in data row 1"),
    ],
)
def test_bad_navigation_files_are_input_errors_naming_file_and_row(tmp_path, name, text, message):
    root = _dataset(tmp_path / "ds")
    path = root / "tgt" / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(InputError, match=message) as e:
        load_dataset(root)
    assert str(path) in str(e.value)


def test_a_thin_base_map_is_reported(tmp_path, caplog):
    """The issue's plaza seed: a base map of a few hundred voxels, every frame unverifiable, no word about it."""
    from lidar_fg.pipeline.run import THIN_BASEMAP_POINTS, build_reference_model

    ds = load_dataset(_dataset(tmp_path / "ds"))
    with caplog.at_level("WARNING", logger="lidar_fg.pipeline.run"):
        ref = build_reference_model(ds.reference)
    assert len(ref.basemap.points) < THIN_BASEMAP_POINTS
    assert f"the base map has only {len(ref.basemap.points)} static points" in caplog.text
