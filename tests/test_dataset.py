"""Dataset folders: write, load lazily, truth, and the bad inputs of a folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.errors import InputError
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.io.truth import TRUTH_COLUMNS
from lidar_fg.types import AhrsSeries, GnssSeries, Recording, ScannerInfo

T_REF = np.array([[0, -1, 0, -10000.5], [1, 0, 0, -35000.25], [0, 0, 1, 12.0], [0, 0, 0, 1.0]])


def _write(root, n=4, fmt="npz", gnss=True):
    ref = ScannerInfo("ref", "reference", model="horizon", pattern="non_repetitive", T_world_sensor=T_REF, clock="gnss")
    tgt = ScannerInfo("tgt", "target", model="avia", pattern="non_repetitive", gnss_lever_arm=[0, 0, 0.29])
    frames = {"ref": [], "tgt": []}
    with DatasetWriter(root, name="unit", crs="EPSG:6677", meta={"simulation": {"seed": 3}}, frame_format=fmt) as w:
        for info in (ref, tgt):
            w.add_scanner(info)
            for k in range(n):
                f = make_frame(
                    200 + k, stamp_ns=1_700_000_000_000_000_000 + k * 100_000_000 + (info.name == "tgt") * 33, seed=k
                )
                frames[info.name].append(f)
                w.write_frame(info.name, f)
        if gnss:
            t = 1.7e9 + np.arange(n) * 0.1
            w.write_gnss(
                "tgt", GnssSeries(t, np.column_stack([-1e4 + t - t[0], -3.5e4 + 0 * t, 10 + 0 * t]), 0.02 + 0 * t)
            )
            w.write_ahrs("tgt", AhrsSeries(t, np.tile([0.1, -0.2, 45.0], (n, 1)), np.full(n, 0.3)))
        rows = [
            dict(
                zip(
                    TRUTH_COLUMNS,
                    [k, 1.7e9 + 0.1 * k, 1.7e9 + 0.1 * k + 0.2, 0.2, 1.0, 2.0, 3.0, 0, 0, 0, 1, "none"],
                    strict=True,
                )
            )
            for k in range(n)
        ]
        w.write_truth(rows, attacks=[{"kind": "tree", "start": 1}])
    return frames


@pytest.mark.parametrize("fmt", ["npz", "pcd"])
def test_write_and_load(tmp_path, fmt):
    frames = _write(tmp_path / "ds", fmt=fmt)
    ds = load_dataset(tmp_path / "ds")
    assert ds.name == "unit" and ds.crs == "EPSG:6677" and ds.meta["simulation"] == {"seed": 3}
    assert ds.reference.name == "ref" and ds.target.name == "tgt"
    np.testing.assert_array_equal(ds.reference.info.T_world_sensor, T_REF)
    np.testing.assert_array_equal(ds.target.info.gnss_lever_arm, [0, 0, 0.29])
    rec = ds.target
    assert isinstance(rec, Recording) and len(rec) == 4
    assert rec.stamps_ns[1] - rec.stamps_ns[0] == 100_000_000
    for k, f in enumerate(rec):
        assert f.index == k and f.scanner == "tgt" and f.stamp_ns == frames["tgt"][k].stamp_ns
        np.testing.assert_array_equal(f.points, frames["tgt"][k].points)
    np.testing.assert_allclose(rec.gnss.xyz[:, 0], -1e4 + np.arange(4) * 0.1, atol=1e-6)
    np.testing.assert_allclose(rec.ahrs.rpy_deg[2], [0.1, -0.2, 45.0])
    truth = ds.truth()
    assert len(truth) == 4 and truth.attacks == [{"kind": "tree", "start": 1}]
    np.testing.assert_allclose(truth.frames["offset_true"], 0.2)
    assert list(truth.frames["attack"]) == ["none"] * 4


def test_recording_is_lazy(tmp_path):
    _write(tmp_path / "ds")
    rec = load_dataset(tmp_path / "ds").target
    for p in (tmp_path / "ds" / "tgt" / "frames").iterdir():
        p.unlink()  # nothing was read at load time; reading now must fail clearly
    with pytest.raises(InputError, match="file not found"):
        rec[0]


def test_duplicate_stamp_in_folder(tmp_path):
    _write(tmp_path / "ds", gnss=False)
    frames_dir = tmp_path / "ds" / "ref" / "frames"
    first = sorted(frames_dir.iterdir())[0]
    (frames_dir / f"{first.stem}.pcd").write_bytes(b"")
    with pytest.raises(InputError, match="duplicate stamp") as e:
        load_dataset(tmp_path / "ds")
    assert first.name in str(e.value)


def test_unknown_extension_in_folder(tmp_path):
    _write(tmp_path / "ds", gnss=False)
    (tmp_path / "ds" / "ref" / "frames" / "123.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"123\.xyz: unknown frame extension"):
        load_dataset(tmp_path / "ds")


def test_decreasing_or_duplicate_stamps_when_writing(tmp_path, frame):
    w = DatasetWriter(tmp_path / "ds")
    w.add_scanner(ScannerInfo("tgt", "target"))
    w.write_frame("tgt", frame)
    with pytest.raises(InputError, match="duplicate stamp"):
        w.write_frame("tgt", frame)
    earlier = make_frame(stamp_ns=frame.stamp_ns - 1)
    with pytest.raises(InputError, match="decreasing stamp"):
        w.write_frame("tgt", earlier)


def test_in_memory_recording_rejects_bad_stamps(frame):
    info = ScannerInfo("tgt", "target")
    with pytest.raises(InputError, match="decreasing stamp"):
        Recording.from_frames(info, [make_frame(stamp_ns=5), make_frame(stamp_ns=3)])
    with pytest.raises(InputError, match="duplicate stamp"):
        Recording.from_frames(info, [make_frame(stamp_ns=5), make_frame(stamp_ns=5)])


def test_bad_dataset_json_and_scanner_json(tmp_path):
    _write(tmp_path / "ds", gnss=False)
    root = tmp_path / "ds"
    sj = root / "ref" / "scanner.json"
    d = json.loads(sj.read_text())
    d["T_world_sensor"] = None
    sj.write_text(json.dumps(d))
    with pytest.raises(InputError, match="reference scanner needs a surveyed T_world_sensor") as e:
        load_dataset(root)
    assert "ref/scanner.json" in str(e.value)
    (root / "dataset.json").write_text("{not json")
    with pytest.raises(InputError, match="invalid JSON"):
        load_dataset(root)
    with pytest.raises(InputError, match="dataset folder not found"):
        load_dataset(tmp_path / "nope")


def test_writer_refuses_non_empty_folder(tmp_path):
    _write(tmp_path / "ds", gnss=False)
    with pytest.raises(InputError, match="not empty"):
        DatasetWriter(tmp_path / "ds")
    DatasetWriter(tmp_path / "ds", overwrite=True).close()
    assert not (tmp_path / "ds" / "ref").exists()
