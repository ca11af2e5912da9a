"""The ``randomised`` scenario: per-seed draws inside the documented ranges, truth consistency, glass, the new
spinning models, rough initial poses of fixed targets and moving targets without navigation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidar_fg.cli import build_parser
from lidar_fg.geometry import T_from_xyz_quat, rotation_angle_deg
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.truth import read_truth
from lidar_fg.sim import SCENARIOS, RandomisedConfig, ScenarioConfig, default_config, simulate
from lidar_fg.sim.actors import MovingBox, StaticMotion
from lidar_fg.sim.clocks import TargetClock
from lidar_fg.sim.core import build_world
from lidar_fg.sim.meshes import Mesh, box
from lidar_fg.sim.randomised import GLASS
from lidar_fg.sim.raycast import cast_sweep
from lidar_fg.sim.scanners import SPINNING_MODELS, default_scanner, make_scanner
from lidar_fg.sim.scene import Ground, StaticScene

NOT_COUNTED = ("parked_car", "rig_person", "rig_vehicle", "rig_robot")  # beside the drawn 3-30 actors


def test_registered_with_defaults_and_cli():
    assert "randomised" in SCENARIOS
    cfg = default_config("randomised")
    assert cfg.randomised == RandomisedConfig() and ScenarioConfig.from_dict(cfg.to_dict()) == cfg
    assert "randomised" not in default_config("street").to_dict()  # the hand-built datasets are unchanged
    assert build_parser().parse_args(["simulate", "randomised", "--out", "x"]).scenario == "randomised"


def test_draws_differ_between_seeds_and_stay_in_ranges():
    rc = RandomisedConfig()
    seen = []
    for seed in range(40, 52):
        w = build_world("randomised", 5, seed)
        d, cfg = w.scenario.draws, w.cfg
        for role, sc in (("reference", cfg.reference), ("target", cfg.target)):
            assert sc.model in rc.models and d[role]["model"] == sc.model
            assert sc.rate_hz in (rc.spinning_rates_hz if sc.model in SPINNING_MODELS else (10.0,))
        assert d["reference"]["mount"] in rc.reference_mounts
        assert rc.reference_height_m[0] <= d["reference"]["height_m"] <= rc.reference_height_m[1]
        mode = d["target"]["mode"]
        assert mode in rc.target_modes and (mode == "fixed") == (not w.scenario.target_is_mobile)
        assert all(rc.area_m[0] <= v <= rc.area_m[1] for v in d["area_m"])
        if mode == "car":
            assert d["road"] is not None and rc.car_rig_speed[0] <= d["target"]["speed"] <= rc.car_rig_speed[1]
        if mode == "fixed":
            assert d["nav"] is False and w.scenario.has_nav is False
            assert rc.target_height_m[0] <= d["target"]["height_m"] <= rc.target_height_m[1]
            assert rc.target_distance_m[0] - 1e-9 <= d["target"]["distance_to_reference_m"]
        else:
            assert not d["initial_pose"] and w.scenario.T_local_target_initial is None
        assert (w.scenario.T_local_target_initial is not None) == d["initial_pose"]
        if d["initial_pose"]:
            assert rc.initial_error_m[0] <= d["initial_error_m"] <= rc.initial_error_m[1]
            assert rc.initial_error_deg[0] <= d["initial_error_deg"] <= rc.initial_error_deg[1]
        counted = sum(n for k, n in d["actor_counts"].items() if k not in NOT_COUNTED)
        assert rc.actors[0] - 1 <= counted <= rc.actors[1]  # (one may find no free place)
        assert rc.actors[0] <= sum(d["actor_kinds_drawn"].values()) <= rc.actors[1]
        assert set(d["actor_kinds_drawn"]) <= set(rc.actor_kinds)
        if d["road"] is None:
            assert "car" not in d["actor_counts"]
        assert rc.drop_rate[0] <= cfg.clock.drop_rate <= rc.drop_rate[1]
        assert cfg.clock.drift_ppm == rc.drift_ppm and cfg.clock.jitter_ms == rc.jitter_ms
        assert rc.gnss_sigma_h_m[0] <= cfg.gnss.sigma_h <= rc.gnss_sigma_h_m[1]
        assert rc.ahrs_yaw_deg[0] <= cfg.ahrs.sigma_yaw_deg <= rc.ahrs_yaw_deg[1]
        seen.append((d["area_m"][0], cfg.reference.model, cfg.target.model, mode, d["nav"]))
    assert len({s[0] for s in seen}) == len(seen)
    for k in range(1, 5):  # models, modes and nav flags all vary over a dozen seeds
        assert len({s[k] for s in seen}) > 1, [s[k] for s in seen]


# ------------------------------------------------------------------------------------------------- runs
def _cfg(**ranges) -> ScenarioConfig:
    return default_config("randomised").replace(randomised=RandomisedConfig(**ranges))


RUNS = {  # name: (seed, frames, config)
    "fixed_initial": (7, 4, _cfg(target_modes=("fixed",), target_mode_weights=(1.0,), initial_pose_prob_fixed=1.0,
                                 actor_kinds=("cyclist", "box"), actors=(6, 10), models=("vlp16", "avia"))),
    "robot_no_nav": (8, 4, _cfg(target_modes=("robot",), target_mode_weights=(1.0,), nav_prob_moving=0.0,
                                models=("vlp16", "os1_64"), spinning_rates_hz=(20.0,))),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("rnd")
    return {name: simulate("randomised", base / name, frames=n, seed=seed, config=cfg, progress=False)
            for name, (seed, n, cfg) in RUNS.items()}


def _world(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize("name", list(RUNS))
def test_truth_and_saved_config_are_consistent(runs, name):
    root = runs[name]
    seed, frames, cfg_in = RUNS[name]
    ds = load_dataset(root)
    meta = json.loads((root / "dataset.json").read_text())
    saved = ScenarioConfig.from_dict(meta["simulation"])
    w = build_world("randomised", frames, seed, cfg_in)
    assert saved == w.cfg and saved.randomised == cfg_in.randomised
    assert ds.reference.info.rate_hz == saved.reference.rate_hz and ds.target.info.rate_hz == saved.target.rate_hz
    truth = read_truth(root / "truth")
    assert len(truth) == len(ds.target)
    assert np.allclose(truth.frames["offset_true"], truth.frames["t_true"] - truth.frames["stamp"], atol=1e-6)
    scene = json.loads((root / "truth" / "scene.json").read_text())
    ck = scene["clock"]
    clock = TargetClock(ck["t_begin"], ck["offset0"], ck["drift"], ck["jitter_sigma"],
                        [(s["t"], s["size"]) for s in ck["steps"]])
    assert np.abs(truth.frames["offset_true"] - clock.offset(truth.frames["t_true"])).max() < 5 * ck["jitter_sigma"]
    assert scene["randomised"]["reference"]["model"] == saved.reference.model
    a = truth.actors()
    kinds = a["kind"].tolist()
    assert {k: kinds.count(k) for k in set(kinds)} == scene["randomised"]["actor_counts"]
    ids = set(a["ids"].tolist())
    n_actor_points = 0
    for rec in (ds.reference, ds.target):
        period = 1.0 / rec.info.rate_hz
        for f in rec:
            assert f.t.min() >= 0 and f.t.max() < period
            lab = truth.labels(rec.name, f.stamp_ns)
            assert len(lab) == len(f) and set(np.unique(lab[lab > 0]).tolist()) <= ids
            n_actor_points += int((lab > 0).sum())
    assert n_actor_points > 0


def test_fixed_target_initial_pose_within_the_drawn_error(runs):
    root = runs["fixed_initial"]
    ds = load_dataset(root)
    scene = json.loads((root / "truth" / "scene.json").read_text())
    d = scene["randomised"]
    assert d["target"]["mode"] == "fixed" and d["initial_pose"] and not d["nav"]
    T_init, T_true = ds.target.info.T_world_sensor, np.asarray(scene["T_world_target"])
    assert T_init is not None
    dist = float(np.linalg.norm(T_init[:3, 3] - T_true[:3, 3]))
    angle = float(rotation_angle_deg(T_init[:3, :3] @ T_true[:3, :3].T))
    assert dist == pytest.approx(d["initial_error_m"], abs=1e-6) and angle == pytest.approx(d["initial_error_deg"],
                                                                                            abs=1e-6)
    truth = read_truth(root / "truth")
    T_frames = T_from_xyz_quat(np.stack([truth.frames[k] for k in "xyz"], 1),
                               np.stack([truth.frames[k] for k in ("qx", "qy", "qz", "qw")], 1))
    assert np.allclose(T_frames, T_true, atol=1e-6)
    assert ds.target.gnss is None and ds.target.ahrs is None
    kinds = set(np.load(root / "truth" / "actors.npz")["kind"].tolist())
    assert kinds & {"cyclist", "box"} and kinds <= {"cyclist", "box", "parked_car", "car"}


def test_moving_target_without_nav_has_no_gnss_or_ahrs(runs):
    root = runs["robot_no_nav"]
    d = json.loads((root / "truth" / "scene.json").read_text())["randomised"]
    assert d["target"]["mode"] == "robot" and d["nav"] is False
    assert not (root / "target" / "gnss.csv").exists() and not (root / "target" / "ahrs.csv").exists()
    info = json.loads((root / "target" / "scanner.json").read_text())
    assert info["T_world_sensor"] is None and "gnss_lever_arm" not in info and "ahrs_sigma_deg" not in info
    assert d["target"]["rate_hz"] == 20.0 and d["reference"]["rate_hz"] == 20.0
    truth = read_truth(root / "truth")
    moved = np.hypot(np.diff(truth.frames["x"]), np.diff(truth.frames["y"]))
    assert np.all(moved > 0.01)  # the robot moves (0.5-1.5 m/s: 2.5-7.5 cm per 50 ms frame)
    a = np.load(root / "truth" / "actors.npz")
    assert a["kind"][list(a["ids"]).index(int(a["rig_id"]))] == "rig_robot"


# --------------------------------------------------------------------------------------- glass, patterns
def test_glass_returns_nothing_but_occludes():
    """A glass panel 5 m ahead covering the left half of the view, a wall at 10 m behind it and a box actor
    between them: no return at all on the left (neither glass, nor box, nor wall), wall and box on the right."""
    wall = box((0.2, 60, 30), (10.1, 0, 0), refl=0.5)
    glass = box((0.02, 30, 30), (5.0, 15.0, 0), refl=GLASS)
    ground = Ground.generate(np.random.default_rng(0), 5.5, 15, -20, 20, 1.0, (0, 0), 0, 0, z0=-1.5)  # behind it
    static = StaticScene(Mesh.concat([wall, glass, ground.mesh(0.3)]), ground)
    actors = [MovingBox(i, StaticMotion(np.array([7.5, y]), 0.0), ground, np.random.default_rng(i), (1.0, 1.0, 2.0))
              for i, y in ((1, 2.0), (2, -2.0))]
    for model in ("avia", "vlp16"):
        s = make_scanner(default_scanner(model), np.random.default_rng(3))
        t_hit, _, refl = static.cast(np.zeros_like(s.rays(0.0).dirs), s.rays(0.0).dirs)
        left = (s.rays(0.0).dirs[:, 1] > 0.05) & (t_hit < 9)
        assert left.sum() > 100 and np.allclose(refl[left], 0.0)
        keep, _, _ = s.returns(np.random.default_rng(4), t_hit[left], np.ones(left.sum()), refl[left])
        assert not keep.any()
        res = cast_sweep(static, actors, s, np.random.default_rng(5), np.eye(4), 0.0, 0.0)
        y = res.points[:, 1]
        assert not np.any(y > 0.05), "a return through or from the glass"
        assert 1 not in res.label and 2 in res.label  # the box behind the glass is hidden, the other seen
        assert np.sum((res.label == 0) & (res.points[:, 0] > 9.5)) > 50  # the wall on the open side


@pytest.mark.parametrize("rate", [10.0, 20.0])
def test_vlp16_and_os1_64_patterns(rate):
    v = make_scanner(default_scanner("vlp16").replace(rate_hz=rate), np.random.default_rng(0))
    p = v.rays(0.0)
    n_col = int(round(1800 * 10 / rate))
    el = np.degrees(np.arcsin(np.clip(p.dirs[:, 2], -1, 1)))
    assert len(p.dirs) == 16 * n_col and v.pattern == "spinning"
    assert np.allclose(np.unique(np.round(el, 6)), np.arange(-15, 16, 2))
    assert np.all(np.diff(p.t) >= 0) and p.t.max() < 1 / rate
    az = np.degrees(np.unwrap(np.arctan2(p.dirs[p.channel == 3, 1], p.dirs[p.channel == 3, 0])))
    assert np.allclose(np.diff(az), -360.0 / n_col, atol=1e-9)  # one turn clockwise per sweep
    o = make_scanner(default_scanner("os1_64").replace(rate_hz=rate), np.random.default_rng(0))
    p = o.rays(0.0)
    el = np.unique(np.round(np.degrees(np.arcsin(np.clip(p.dirs[:, 2], -1, 1))), 6))
    assert len(p.dirs) == 64 * 1024 and len(el) == 64
    assert el[0] == pytest.approx(-22.5) and el[-1] == pytest.approx(22.5) and np.allclose(np.diff(el), 45 / 63)
    assert np.all(np.diff(p.t) >= 0) and p.t.max() < 1 / rate
