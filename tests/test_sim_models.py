"""Scanner patterns, return model and clock model of the simulator (no full scenes)."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_fg.attacks import parse_attack_spec
from lidar_fg.errors import ConfigError
from lidar_fg.sim import default_config
from lidar_fg.sim.clocks import ClockConfig, TargetClock
from lidar_fg.sim.core import _timeline
from lidar_fg.sim.meshes import box
from lidar_fg.sim.scanners import VLP32C_ELEVATION_DEG, default_scanner, make_scanner
from lidar_fg.sim.scene import Ground, StaticScene


def _angles(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))


def test_vlp32c_pattern_layout_and_times():
    s = make_scanner(default_scanner("vlp32c"), np.random.default_rng(0))
    p = s.rays(0.0)
    assert len(p.dirs) == 57_600
    _, el = _angles(p.dirs)
    assert el.min() == pytest.approx(-25.0, abs=1e-6) and el.max() == pytest.approx(15.0, abs=1e-6)
    assert np.allclose(np.sort(np.unique(np.round(el, 3))), np.sort(np.unique(np.round(VLP32C_ELEVATION_DEG, 3))))
    assert np.all(np.diff(p.t) >= 0), "per-point time must be monotonic in firing (column, laser) order"
    assert p.t.min() == 0.0 and p.t.max() < 0.1
    az, _ = _angles(p.dirs[p.channel == 5])  # one laser: 1800 steps of 0.2 deg, one full turn, clockwise
    step = np.diff(np.unwrap(np.radians(az)))
    assert len(az) == 1800 and np.allclose(np.degrees(step), -0.2, atol=1e-9)


@pytest.mark.parametrize("model,half_h,half_v", [("avia", 35.2, 38.6), ("horizon", 40.85, 12.55)])
def test_livox_fov_count_and_changing_coverage(model, half_h, half_v):
    s = make_scanner(default_scanner(model), np.random.default_rng(1))
    grids = []
    for k in range(6):
        p = s.rays(k * 0.1)
        assert len(p.dirs) == 24_000 and np.all((p.t >= 0) & (p.t < 0.1)) and np.all(np.diff(p.t) > 0)
        az, el = _angles(p.dirs)
        assert np.abs(az).max() <= half_h + 0.05 and np.abs(el).max() <= half_v + 0.05
        assert np.abs(az).max() > 0.9 * half_h and np.abs(el).max() > 0.9 * half_v
        g = np.zeros((360, 360), bool)
        g[np.floor((el + 45) * 4).astype(int), np.floor((az + 45) * 4).astype(int)] = True  # 0.25-degree cells
        grids.append(g)
    jacc = (grids[0] & grids[1]).sum() / (grids[0] | grids[1]).sum()
    assert jacc < 0.8, f"consecutive frames cover nearly the same cells (Jaccard {jacc:.2f})"
    union = np.logical_or.reduce(grids).sum()
    assert union > 1.25 * grids[0].sum(), "coverage must grow when frames are integrated"


def test_return_model_noise_and_dropouts():
    """A wall at 10 m: range noise sigma as configured; a grazing far floor loses returns."""
    wall = box((0.2, 200, 200), (10.1, 0, 0), refl=0.5)
    g = Ground.generate(np.random.default_rng(0), -5, 5, -5, 5, 1.0, (0, 0), 0, 0)
    scene = StaticScene(wall, g)
    cfg = default_scanner("avia")
    s = make_scanner(cfg, np.random.default_rng(2))
    d = s.rays(0.0).dirs
    t, c, r = scene.cast(np.zeros_like(d), d)
    keep, rng_noisy, _ = s.returns(np.random.default_rng(3), t, c, r)
    assert keep.mean() > 0.9
    resid = rng_noisy[keep] - t[keep]
    assert abs(resid.std() - cfg.range_sigma) < 0.1 * cfg.range_sigma and abs(resid.mean()) < 0.002
    # far, grazing incidence, dark: most returns drop
    keep_far, _, _ = s.returns(np.random.default_rng(4), np.full(5000, 150.0), np.full(5000, 0.05), np.full(5000, 0.1))
    keep_near, _, _ = s.returns(np.random.default_rng(4), np.full(5000, 8.0), np.full(5000, 0.05), np.full(5000, 0.1))
    assert keep_far.mean() < 0.05 < 0.5 < keep_near.mean()
    keep_max, _, _ = s.returns(np.random.default_rng(4), np.full(10, cfg.max_range + 1), np.ones(10), np.ones(10))
    assert not keep_max.any()


def test_clock_model_offsets_follow_drift_jitter_and_steps():
    cfg = default_config("rooftop")
    cfg = cfg.replace(clock=ClockConfig(ntp_step_rate_hz=0.02, drop_rate=0.05))
    tl = _timeline(cfg, np.random.default_rng(7), 4000)
    ck = tl.clock
    assert -0.5 <= ck.offset0 <= 0.5 and abs(ck.drift) <= 50e-6 and 1e-3 <= ck.jitter <= 3e-3
    assert len(ck.steps) >= 1, "this seed/rate should produce NTP steps"
    offset_true = tl.t_tgt - tl.stamp_tgt_ns * 1e-9
    resid = offset_true - ck.offset(tl.t_tgt)
    assert abs(resid.std() / ck.jitter - 1) < 0.08 and abs(resid.mean()) < 3 * ck.jitter / np.sqrt(len(resid))
    # without the steps the residual is off by the step sizes after each step
    no_steps = TargetClock(ck.t_begin, ck.offset0, ck.drift, ck.jitter, [])
    big = max(abs(s) for _, s in ck.steps)
    assert np.abs(offset_true - no_steps.offset(tl.t_tgt)).max() > 0.5 * big
    # dropped frames, sweeps spaced by the drifting period, phase independent of the reference
    assert 0.03 < 1 - len(tl.t_tgt) / 4000 < 0.07
    gaps = np.diff(tl.t_tgt)
    assert np.allclose(gaps[gaps < 0.15], 0.1 / (1 - ck.drift), rtol=0, atol=1e-6)
    assert np.all(np.diff(tl.stamp_tgt_ns) > 0)
    k = (tl.t_ref - tl.t_ref[0]) / 0.1
    assert np.allclose(k, np.round(k), atol=1e-4)
    phase = np.mod(tl.t_tgt[0] - tl.t_ref[0], 0.1)
    assert 1e-4 < phase < 0.1 - 1e-4


def test_parse_attack_spec():
    assert parse_attack_spec("tree:start=10,end=50,x=1.5,name=pine") == {
        "kind": "tree", "start": 10, "end": 50, "x": 1.5, "name": "pine"}
    assert parse_attack_spec("replay") == {"kind": "replay"}
    for bad in ("", "tree:start", "tree:start=1,start=2", "9x:a=1", "tree:=3"):
        with pytest.raises(ConfigError):
            parse_attack_spec(bad)
