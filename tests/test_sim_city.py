"""The ``city`` scenario: several references, many targets, each target with its own clock and truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_sim_dataset import _mesh_distance, _world

from lidar_fg.errors import ConfigError, InputError
from lidar_fg.geometry import T_from_xyz_quat
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.truth import TRUTH_COLUMNS
from lidar_fg.sim import SCENARIOS, default_config, simulate
from lidar_fg.sim.clocks import TargetClock

SEED, FRAMES = 7, 8
REFS = ["reference", "reference_2", "reference_3"]
TARGETS = ["car_01", "car_02", "walker_01"]


def small_city():
    """Two cars and a walker on a 2 x 2 grid: the default city's code paths at a fraction of its cost."""
    cfg = default_config("city")
    return cfg.replace(city=cfg.city.replace(car_targets=2, walker_targets=1, streets_x=(2, 2), streets_y=(2, 2)))


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    return simulate("city", tmp_path_factory.mktemp("city") / "ds", frames=FRAMES, seed=SEED, config=small_city(),
                    progress=False)


def _scene(root: Path) -> dict:
    return json.loads((root / "truth" / "scene.json").read_text())


def test_registered_with_documented_defaults():
    assert "city" in SCENARIOS
    cfg = default_config("city")
    assert cfg.reference.model == "vlp32c" and cfg.target.model == "avia"
    assert cfg.city.references == 3 and cfg.city.car_targets + cfg.city.walker_targets >= 10
    assert cfg.city.streets_x[0] >= 2 and cfg.city.streets_y[0] >= 2
    assert cfg.layout.rig_speed == (5.0, 10.0)
    with pytest.raises(ConfigError, match="streets"):
        cfg.city.replace(streets_x=(1, 2))


def test_dataset_has_every_reference_and_target(city):
    ds = load_dataset(city)
    assert [r.name for r in ds.references] == REFS and [t.name for t in ds.targets] == TARGETS
    assert ds.reference.name == "reference" and ds.target.name == "car_01"
    poses = []
    for r in ds.references:
        T = r.info.T_world_sensor
        assert r.info.clock == "gnss" and r.info.pattern == "spinning" and len(r) == len(ds.reference)
        assert 1e4 <= abs(T[0, 3]) <= 1e5 and 1e4 <= abs(T[1, 3]) <= 1e5
        poses.append(T[:3, 3])
    assert min(np.linalg.norm(a - b) for i, a in enumerate(poses) for b in poses[i + 1:]) > 20  # other intersections
    for t in ds.targets:
        assert t.info.clock == "ntp" and t.info.T_world_sensor is None and t.info.pattern == "non_repetitive"
        assert t.gnss is not None and t.ahrs is not None and len(t.gnss.t) > 0
    scene = _scene(city)
    assert list(scene["references"]) == REFS and list(scene["targets"]) == TARGETS
    assert [scene["targets"][n]["kind"] for n in TARGETS] == ["car", "car", "walker"]
    assert all(scene["targets"][n]["mobile"] and scene["targets"][n]["model"] == "avia" for n in TARGETS)
    assert set(scene["points_per_frame"]) == set(REFS + TARGETS)
    for n in REFS:
        assert np.allclose(scene["references"][n], ds.recordings[n].info.T_world_sensor)


def test_truth_of_each_target(city):
    ds = load_dataset(city)
    scene = _scene(city)
    ref_t = ds.select().truth().reference_frames()["t_true"]
    offsets = {}
    for name in TARGETS:
        view = ds.select(name)
        truth = view.truth()
        rec = view.target
        assert truth.root == city / "truth" / name and list(truth.frames) == list(TRUTH_COLUMNS)
        assert len(truth) == len(rec) >= FRAMES - 2
        assert np.allclose(truth.frames["stamp"], rec.stamps, atol=1e-6)
        assert np.allclose(truth.frames["offset_true"], truth.frames["t_true"] - truth.frames["stamp"], atol=1e-6)
        ck = scene["targets"][name]["clock"]
        clock = TargetClock(ck["t_begin"], ck["offset0"], ck["drift"], ck["jitter_sigma"],
                            [(s["t"], s["size"]) for s in ck["steps"]])
        assert np.abs(truth.frames["offset_true"] - clock.offset(truth.frames["t_true"])).max() < 5 * ck["jitter_sigma"]
        assert np.array_equal(truth.reference_frames()["t_true"], ref_t)  # references cover every target
        assert ref_t[0] < truth.frames["t_true"][0] and ref_t[-1] > truth.frames["t_true"][-1]
        assert int(truth.actors()["rig_id"]) == scene["targets"][name]["rig_id"]
        assert truth.labels(name, int(rec.stamps_ns[0])).shape == (len(rec[0]),)
        offsets[name] = clock.offset0
    # independent clocks: no two targets share an offset
    vals = sorted(offsets.values())
    assert min(np.diff(vals)) > 1e-3, offsets
    # truth/ itself is the first target's
    assert (city / "truth" / "frames.csv").read_text() == (city / "truth" / "car_01" / "frames.csv").read_text()


def test_target_frames_finite_never_see_own_rig(city):
    ds = load_dataset(city)
    scene = _scene(city)
    for name in TARGETS:
        truth = ds.select(name).truth()
        rec = ds.recordings[name]
        sizes = []
        for f in rec:
            assert np.isfinite(f.points).all() and f.t is not None and f.t.min() >= 0 and f.t.max() < 0.1
            assert not np.any(truth.labels(name, f.stamp_ns) == scene["targets"][name]["rig_id"])
            sizes.append(len(f))
        assert np.mean(np.array(sizes) > 5000) >= 0.8, (name, sizes)


def test_static_points_lie_on_the_scene_at_each_targets_truth(city):
    """Every target's static points, mapped with its own truth poses at their per-point times, lie on the mesh."""
    from lidar_fg.sim.core import build_world

    ds = load_dataset(city)
    w = build_world("city", FRAMES, SEED, small_city())
    assert [t.name for t in w.targets] == TARGETS
    for run in w.targets:
        truth = ds.select(run.name).truth()
        k = len(truth) // 2
        f = ds.recordings[run.name][k]
        T_true = T_from_xyz_quat(np.array([truth.frames[c][k] for c in "xyz"]),
                                 np.array([truth.frames[c][k] for c in ("qx", "qy", "qz", "qw")]))
        tau = truth.frames["t_true"][k] - w.timeline.t_begin
        assert np.allclose(T_true, w.T_world_local @ run.pose(np.array([tau]))[0], atol=1e-6)
        m = truth.labels(run.name, f.stamp_ns) == 0
        T_pt = w.T_world_local @ run.pose(tau + f.t[m])
        d = _mesh_distance(w, _world(f.points[m], T_pt))
        assert np.mean(d < 3 * w.cfg.target.range_sigma) > 0.98, run.name


def test_references_see_the_rigs(city):
    ds = load_dataset(city)
    truth = ds.select().truth()
    rigs = {v["rig_id"] for v in _scene(city)["targets"].values()}
    seen = set()
    for r in ds.references:
        for f in r:
            lab = truth.labels(r.name, f.stamp_ns)
            seen |= {a for a in rigs if (lab == a).sum() >= 20}
    assert len(seen) >= 2, seen


def test_same_seed_same_files(city, tmp_path):
    again = simulate("city", tmp_path / "again", frames=FRAMES, seed=SEED, config=small_city(), progress=False)
    files = sorted(p.relative_to(city) for p in city.rglob("*") if p.is_file() and not p.name.startswith("."))
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file() and not p.name.startswith("."))
    for p in files:
        assert (city / p).read_bytes() == (again / p).read_bytes(), p


def test_attacks_need_a_single_target(city, tmp_path):
    from lidar_fg.attacks import attack_dataset

    with pytest.raises(ConfigError, match="single-target"):
        simulate("city", tmp_path / "attacked", frames=2, seed=SEED, config=small_city(), attacks=["tree"],
                 progress=False)
    assert not (tmp_path / "attacked").exists()
    with pytest.raises(InputError, match="single-target"):
        attack_dataset(city, tmp_path / "copy", ["tree"])
    assert not (tmp_path / "copy").exists()


def test_cli_simulates_city(tmp_path):
    from lidar_fg.cli import main

    out = tmp_path / "cli"
    assert main(["simulate", "city", "--frames", "1", "--seed", "3", "--out", str(out), "--quiet",
                 "--set", "city.car_targets=1", "--set", "city.walker_targets=1", "--set", "city.streets_x=[2,2]",
                 "--set", "city.streets_y=[2,2]"]) == 0
    ds = load_dataset(out)
    assert [t.name for t in ds.targets] == ["car_01", "walker_01"] and len(ds.references) == 3
