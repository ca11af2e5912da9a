"""End-to-end simulator tests: written datasets against their own ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidar_fg.errors import LidarFgError
from lidar_fg.geometry import T_from_xyz_quat
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.truth import TRUTH_COLUMNS, read_truth
from lidar_fg.sim import SCENARIOS, ScenarioConfig, simulate
from lidar_fg.sim.clocks import TargetClock

# documented points-per-frame ranges (docs/simulator.md), per model
PPF = {"vlp32c": (20_000, 57_600), "avia": (8_000, 24_000), "horizon": (8_000, 24_000)}


SEEDS = {"rooftop": 0, "playground": 1, "street": 2}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sim")
    out = {}
    for name, n in (("rooftop", 14), ("playground", 4), ("street", 5)):
        out[name] = simulate(name, base / name, frames=n, seed=SEEDS[name], preview=(name == "rooftop"),
                             progress=False)
    return out


def _labels(root: Path, scanner: str, stamp_ns: int) -> np.ndarray:
    return read_truth(root / "truth").labels(scanner, stamp_ns)


def test_scenario_names():
    assert SCENARIOS == ("rooftop", "playground", "street", "randomised", "city")


@pytest.mark.parametrize("name", ["rooftop", "playground", "street"])
def test_dataset_loads_and_matches_contract(runs, name):
    root = runs[name]
    ds = load_dataset(root)
    meta = json.loads((root / "dataset.json").read_text())
    cfg = ScenarioConfig.from_dict(meta["simulation"])
    assert cfg.scenario == name and ds.crs == "EPSG:6677"
    ref, tgt = ds.reference, ds.target
    T = ref.info.T_world_sensor
    assert 1e4 <= abs(T[0, 3]) <= 1e5 and 1e4 <= abs(T[1, 3]) <= 1e5
    assert ref.info.clock == "gnss" and tgt.info.T_world_sensor is None
    mobile = name != "playground"
    assert (tgt.gnss is not None) == mobile and (tgt.ahrs is not None) == mobile
    if mobile:
        assert np.linalg.norm(tgt.info.gnss_lever_arm) == pytest.approx(0.29)
    for rec, model in ((ref, cfg.reference.model), (tgt, cfg.target.model)):
        assert rec.info.pattern == ("spinning" if model == "vlp32c" else "non_repetitive")
        lo, hi = PPF[model]
        for f in rec:
            assert lo <= len(f) <= hi, f"{name} {rec.name} {model}: {len(f)} points"
            assert f.t is not None and f.t.min() >= 0 and f.t.max() < 0.1
            if model == "vlp32c":
                assert np.all(np.diff(f.t) >= 0)
            assert len(_labels(root, rec.name, f.stamp_ns)) == len(f)
    truth = read_truth(root / "truth")
    assert len(truth) == len(tgt) and list(truth.frames) == list(TRUTH_COLUMNS)
    assert np.allclose(truth.frames["stamp"], tgt.stamps, atol=1e-6)
    assert np.allclose(truth.frames["offset_true"], truth.frames["t_true"] - truth.frames["stamp"], atol=1e-6)
    assert set(truth.frames["attack"]) == {"none"}
    rf = np.genfromtxt(root / "truth" / "reference_frames.csv", delimiter=",", names=True)
    assert len(rf) == len(ref) and np.allclose(rf["t_true"], ref.stamps, atol=1e-6)
    assert rf["t_true"][0] < truth.frames["t_true"][0] and rf["t_true"][-1] > truth.frames["t_true"][-1]
    scene = json.loads((root / "truth" / "scene.json").read_text())
    ck = scene["clock"]
    clock = TargetClock(ck["t_begin"], ck["offset0"], ck["drift"], ck["jitter_sigma"],
                        [(s["t"], s["size"]) for s in ck["steps"]])
    resid = truth.frames["offset_true"] - clock.offset(truth.frames["t_true"])
    assert np.abs(resid).max() < 5 * ck["jitter_sigma"]
    if not mobile:
        T_true = T_from_xyz_quat(np.stack([truth.frames[k] for k in "xyz"], 1),
                                 np.stack([truth.frames[k] for k in ("qx", "qy", "qz", "qw")], 1))
        assert np.allclose(T_true, np.asarray(scene["T_world_target"]), atol=1e-6)


def _world(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    if T.ndim == 2:
        return points @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]


def _in_box(p: np.ndarray, a, i: int, t: np.ndarray, margin: float = 0.08) -> np.ndarray:
    c = np.stack([np.interp(t, a["times"], a["positions"][i, :, k]) for k in range(3)], 1)
    yaw = np.interp(t, a["times"], np.unwrap(a["yaw"][i]))
    d = p - c
    lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
    half = a["sizes"][i] / 2 + margin
    return (np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & (np.abs(d[:, 2]) < half[2])


@pytest.mark.parametrize("name", ["rooftop", "street"])
def test_moving_actor_points_sit_on_truth_tracks(runs, name):
    """Reference points labelled as an actor lie in its truth box at their per-point times, not 1 m along the track."""
    root = runs[name]
    ds = load_dataset(root)
    a = read_truth(root / "truth").actors()
    speed = np.linalg.norm(np.diff(a["positions"], axis=1), axis=2).max(1) / np.diff(a["times"])[0]
    T = ds.reference.info.T_world_sensor
    right, wrong, n_moving = [], [], 0
    for f in ds.reference:
        lab = _labels(root, "reference", f.stamp_ns)
        for aid in np.unique(lab[lab > 0]):
            i = int(np.flatnonzero(a["ids"] == aid)[0])
            m = lab == aid
            if speed[i] < 0.7 or m.sum() < 5:
                continue
            n_moving += 1
            p = _world(f.points[m], T)
            tp = f.stamp + f.t[m]
            right.append(_in_box(p, a, i, tp).mean())
            wrong.append(_in_box(p, a, i, tp + 1.0 / speed[i]).mean())  # 1 m along the track
    assert n_moving >= 5
    assert np.median(right) > 0.98 and np.mean(right) > 0.95
    assert np.median(wrong) < 0.6


def test_reference_sees_rig_at_truth_pose(runs):
    root = runs["rooftop"]
    ds = load_dataset(root)
    truth = read_truth(root / "truth")
    rig = int(np.load(root / "truth" / "actors.npz")["rig_id"])
    T = ds.reference.info.T_world_sensor
    t_tr = truth.frames["t_true"]
    seen = 0
    for f in ds.reference:
        lab = _labels(root, "reference", f.stamp_ns)
        m = lab == rig
        if m.sum() < 5 or not (t_tr[0] <= f.stamp <= t_tr[-1]):
            continue
        seen += 1
        p = _world(f.points[m], T)
        s = np.stack([np.interp(f.stamp + f.t[m], t_tr, truth.frames[k]) for k in "xyz"], 1)
        d_xy = np.linalg.norm(p[:, :2] - s[:, :2], axis=1)
        assert np.median(d_xy) < 0.6 and np.all(p[:, 2] < s[:, 2] + 0.45)
    assert seen >= 3


def _mesh_distance(world, points_world: np.ndarray) -> np.ndarray:
    """Distance of world points to the (rebuilt) static mesh of the scenario."""
    import open3d as o3d

    from lidar_fg.geometry import invert

    mesh = world.scenario.static.mesh
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    p_local = _world(points_world, invert(world.T_world_local)).astype(np.float32)
    return scene.compute_distance(o3d.core.Tensor(p_local)).numpy()


@pytest.mark.parametrize("name", ["rooftop", "street"])
def test_static_points_lie_on_scene_at_truth_poses(runs, name):
    """Static points of both scanners, mapped with truth poses at their per-point times, lie on the mesh
    within the range noise; a fast target's points do not when its frame-start pose is used for all."""
    from lidar_fg.sim.core import build_world

    root = runs[name]
    ds = load_dataset(root)
    frames = len(read_truth(root / "truth"))
    w = build_world(name, int(json.loads((root / "dataset.json").read_text())["simulation_run"]["frames"]),
                    SEEDS[name])
    assert frames == len(w.timeline.t_tgt)
    f = ds.reference[len(ds.reference) // 2]
    m = _labels(root, "reference", f.stamp_ns) == 0
    d = _mesh_distance(w, _world(f.points[m], ds.reference.info.T_world_sensor))
    sigma = w.cfg.reference.range_sigma
    assert np.mean(d < 3 * sigma) > 0.98
    truth = read_truth(root / "truth")
    sigma = w.cfg.target.range_sigma
    for k in (0, frames // 2):
        f = ds.target[k]
        m = _labels(root, "target", f.stamp_ns) == 0
        T_true = T_from_xyz_quat(np.array([truth.frames[c][k] for c in "xyz"]),
                                 np.array([truth.frames[c][k] for c in ("qx", "qy", "qz", "qw")]))
        assert np.allclose(T_true, w.T_world_local @ w.scenario.T_local_target(w.timeline.t_tgt[k] -
                                                                                w.timeline.t_begin)[0], atol=1e-6)
        T_pt = w.T_world_local @ w.scenario.T_local_target(truth.frames["t_true"][k] + f.t[m] - w.timeline.t_begin)
        d = _mesh_distance(w, _world(f.points[m], T_pt))
        assert np.mean(d < 3 * sigma) > 0.98, f"frame {k}: {np.mean(d < 3 * sigma):.3f}"
        if w.scenario.rig_speed > 3.0:  # a car: without motion compensation the points leave the surfaces
            d_start = _mesh_distance(w, _world(f.points[m], T_true))
            assert np.mean(d_start < 3 * sigma) < 0.9


def test_preview_and_tracks_written(runs):
    root = runs["rooftop"]
    png = root / "preview.png"
    assert png.is_file() and png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
    a = np.load(root / "truth" / "actors.npz")
    n = len(a["ids"])
    assert n >= 5 and a["positions"].shape == (n, len(a["times"]), 3) and a["sizes"].shape == (n, 3)
    assert {"rig_person", "pedestrian"} <= set(a["kind"].tolist())
    assert np.all(np.diff(a["times"]) > 0)


def test_same_seed_same_output_other_seed_other_layout(tmp_path):
    a = simulate("rooftop", tmp_path / "a", frames=2, seed=11, progress=False)
    b = simulate("rooftop", tmp_path / "b", frames=2, seed=11, progress=False)
    c = simulate("rooftop", tmp_path / "c", frames=2, seed=12, progress=False)
    da, db, dc = load_dataset(a), load_dataset(b), load_dataset(c)
    for rec in ("reference", "target"):
        assert list(da.recordings[rec].stamps_ns) == list(db.recordings[rec].stamps_ns)
        for fa, fb in zip(da.recordings[rec], db.recordings[rec], strict=True):
            assert np.array_equal(fa.points, fb.points) and np.array_equal(fa.t, fb.t)
    assert (a / "truth" / "frames.csv").read_text() == (b / "truth" / "frames.csv").read_text()
    assert not np.allclose(da.reference.info.T_world_sensor, dc.reference.info.T_world_sensor)
    sa = json.loads((a / "truth" / "scene.json").read_text())
    sc = json.loads((c / "truth" / "scene.json").read_text())
    assert sa["n_static_triangles"] != sc["n_static_triangles"]
    with pytest.raises(LidarFgError, match="exists"):
        simulate("rooftop", tmp_path / "a", frames=1, seed=11, progress=False)


def test_gnss_latlon_option(tmp_path):
    cfg = ScenarioConfig.from_dict({"gnss": {"latlon": True}})
    a = simulate("rooftop", tmp_path / "ll", frames=1, seed=5, config=cfg, progress=False)
    b = simulate("rooftop", tmp_path / "xy", frames=1, seed=5, progress=False)
    assert "lat" in (a / "target" / "gnss.csv").read_text().splitlines()[0]
    ga, gb = load_dataset(a).target.gnss, load_dataset(b).target.gnss
    assert np.allclose(ga.t, gb.t) and np.abs(ga.xyz - gb.xyz).max() < 1e-3
