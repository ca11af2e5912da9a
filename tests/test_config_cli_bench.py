"""Config objects, the CLI's error mapping, and the benchmark runner."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest
from conftest import make_frame

from lidar_fg.bench.registry import BenchContext, to_markdown
from lidar_fg.bench.runner import run
from lidar_fg.cli import main
from lidar_fg.config import Config
from lidar_fg.errors import ConfigError
from lidar_fg.io.dataset import DatasetWriter
from lidar_fg.types import ScannerInfo


@dataclass
class Inner(Config):
    voxel: float = 0.2
    neighbours: int = 20


@dataclass
class Outer(Config):
    name: str = "x"
    window: tuple[float, float] = (-0.5, 0.5)
    inner: Inner = field(default_factory=Inner)


def test_config_round_trip_and_unknown_keys(tmp_path):
    c = Outer(name="y", inner=Inner(voxel=0.1))
    back = Outer.load(c.save(tmp_path / "c.json"))
    assert back == c and isinstance(back.inner, Inner) and back.window == (-0.5, 0.5)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['voxl'\]"):
        Outer.from_dict({"inner": {"voxl": 1}})


@dataclass
class Choosy(Config):
    mode: str = "a"
    names: tuple[str, ...] = ("p",)
    sigma: float | None = None
    count: int = 1
    flag: bool = False

    choices = {"mode": ("a", "b"), "names": ("p", "q")}


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"mode": "c"}, r"Choosy.mode: unknown option 'c'; options: a, b"),
        ({"names": ["p", "r"]}, r"Choosy.names: unknown option 'r'"),
        ({"sigma": "fast"}, r"Choosy.sigma must be float \| None, got 'fast'"),
        ({"count": 1.5}, r"Choosy.count must be an integer, got 1.5"),
        ({"count": True}, r"Choosy.count must be an integer"),
        ({"flag": 1}, r"Choosy.flag must be bool, got 1"),
        ({"names": "p"}, r"Choosy.names must be tuple\[str, ...\]"),
    ],
)
def test_config_values_checked_when_built(values, message):
    with pytest.raises(ConfigError, match=message):
        Choosy.from_dict(values)
    with pytest.raises(ConfigError, match=message):  # built in code, too
        Choosy(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
    ok = Choosy.from_dict({"mode": "b", "names": ["q", "p"], "sigma": 2, "count": 3, "flag": True})
    assert ok.names == ("q", "p") and ok.sigma == 2


def test_cli_bad_config_is_exit_3_before_any_work(tmp_path, capsys):
    from lidar_fg.integrity import DetectConfig
    from lidar_fg.sync import SyncConfig

    root = _dataset(tmp_path / "ds")
    bad = SyncConfig().to_dict()
    bad["pipeline"]["locate"]["method"] = "magic"
    (tmp_path / "sync.json").write_text(json.dumps(bad))
    assert main(["sync", str(root), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "sync.json")]) == 3
    err = capsys.readouterr().err
    assert "sync.json" in err and "LocateConfig.method: unknown option 'magic'" in err
    assert not (tmp_path / "o").exists()
    bad = DetectConfig().to_dict()
    bad["integrity"]["alpha"] = "0.01"
    (tmp_path / "detect.json").write_text(json.dumps(bad))
    assert main(["detect", str(root), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "detect.json")]) == 3
    assert "IntegrityConfig.alpha must be a number, got '0.01'" in capsys.readouterr().err


def _dataset(root):
    with DatasetWriter(root, name="cli") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo("tgt", "target"))
        for k in range(3):
            w.write_frame("ref", make_frame(100, stamp_ns=10**9 + k * 10**8, seed=k))
            w.write_frame("tgt", make_frame(100, stamp_ns=10**9 + k * 10**8 + 7, seed=k + 5))
    return root


def test_cli_info(tmp_path, capsys):
    assert main(["info", str(_dataset(tmp_path / "ds"))]) == 0
    out = capsys.readouterr().out
    assert "Recording('tgt', role=target" in out and "frames=3" in out and "measured rate 10.00 Hz" in out


def test_cli_bad_input_exit_code_names_file(tmp_path, capsys):
    root = _dataset(tmp_path / "ds")
    (root / "tgt" / "frames" / "5.xyz").write_text("")
    assert main(["info", str(root)]) == 2
    err = capsys.readouterr().err
    assert "5.xyz" in err and "unknown frame extension" in err


def test_bench_runner_writes_json_and_markdown(tmp_path):
    res = run(["io.*"], out=tmp_path, quick=True, echo=lambda s: None)
    data = json.loads((tmp_path / "bench.json").read_text())
    assert set(data["benchmarks"]) == {"io.read_pcd_100k", "io.iterate_300_frames"}
    entry = data["benchmarks"]["io.read_pcd_100k"]
    assert entry["metrics"]["points_binary"] == 100_000
    assert entry["timings"]["read_binary"]["median_ms"] > 0
    assert data["benchmarks"]["io.iterate_300_frames"]["metrics"]["frames_per_s_median"] > 0
    md = (tmp_path / "bench.md").read_text()
    assert md == to_markdown(res) and "| io.read_pcd_100k | read_binary |" in md and "Machine:" in md


def test_bench_unknown_name():
    with pytest.raises(ValueError, match="no benchmark matches"):
        run(["nope.*"], echo=lambda s: None)


def test_bench_context_quick_repeat(tmp_path):
    assert BenchContext(tmp=tmp_path, quick=True).repeat(20) == 3
    assert BenchContext(tmp=tmp_path).repeat(20) == 20


def test_cli_import_pcd_folder(tmp_path, capsys):
    from lidar_fg.io.dataset import load_dataset
    from lidar_fg.io.frames import write_frame

    src = tmp_path / "pcds"
    frames = [make_frame(50, stamp_ns=1_600_000_000_000_000_000 + k * 100_000_000, seed=k) for k in range(3)]
    for f in frames:
        write_frame(src / f"{f.stamp_ns}.pcd", f)
    T = np.eye(4)
    T[:3, 3] = [-9000.0, -35000.0, 5.0]
    np.savetxt(tmp_path / "T.txt", T)
    code = main(["import", str(src), "--out", str(tmp_path / "ds"), "--scanner", "rs", "--role", "reference",
                 "--T-world-sensor", str(tmp_path / "T.txt"), "--clock", "gnss"])
    assert code == 0, capsys.readouterr().err
    rec = load_dataset(tmp_path / "ds").reference
    assert rec.name == "rs" and len(rec) == 3 and rec.info.clock == "gnss"
    np.testing.assert_array_equal(rec.info.T_world_sensor, T)
    np.testing.assert_array_equal(rec[2].points, frames[2].points)
    assert rec.stamps_ns.tolist() == [f.stamp_ns for f in frames]


def test_cli_names_the_simulator_scenarios_and_rejects_others(tmp_path, capsys):
    from lidar_fg.cli import SCENARIO_NAMES
    from lidar_fg.sim import SCENARIOS

    assert SCENARIO_NAMES == SCENARIOS
    assert main(["simulate", "harbour", "--frames", "2", "--out", str(tmp_path / "x")]) == 3
    assert "unknown scenario 'harbour'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
