"""Stage d: registration against the base map, time similarity and the paper baseline, against the
simulator's truth. Tolerances are about 2x the values measured on the same data (noted next to each)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lidar_fg.guarantee import (
    OffsetLikelihood,
    PaperConfig,
    PaperTimeGuarantee,
    TargetPose,
    TimeConfig,
    TimeSimilarity,
    deskew,
    nearest_frame,
    remap_degenerate,
    run_sequence,
    summarise,
    twists_from_poses,
)
from lidar_fg.metrics.guarantee import evaluate_offsets, evaluate_poses
from lidar_fg.registration import RegistrationConfig


@pytest.fixture(scope="module")
def rooftop(tmp_path_factory):
    """20 target frames of rooftop (seed 1: the target sees some structure besides the deck)."""
    from lidar_fg.io.dataset import load_dataset
    from lidar_fg.pipeline.run import build_reference_model, initialise_target
    from lidar_fg.sim import simulate

    path = simulate("rooftop", out=tmp_path_factory.mktemp("sim") / "rooftop", frames=20, seed=1, progress=False)
    ds = load_dataset(path)
    ref = build_reference_model(ds.reference)
    init = initialise_target(ref, ds.target)
    rig = init.rig.track_ids
    res = run_sequence(ref, ds.target, init.T_map_sensor, modes=("frame", "continuous"), rig_track_ids=rig)
    return SimpleNamespace(ds=ds, ref=ref, init=init, res=res, truth=ds.truth().frames)


def test_offset_estimate_within_tolerance_of_truth(rooftop):
    ev = evaluate_offsets(rooftop.res.likelihoods["continuous"], rooftop.truth, rooftop.ref.times)
    # measured: 20/20 informative, median |error| 23 ms, p95 108 ms, assignment 65 %
    assert ev["informative"] >= 15
    assert ev["offset_err_median_ms"] < 50
    assert ev["assignment_rate_informative"] >= 0.4
    # the clock offset is hundreds of ms: the estimate beats "offset = 0" by far
    off = rooftop.truth["offset_true"]
    assert abs(np.median(off)) > 0.05 and ev["offset_err_median_ms"] < 0.5 * abs(np.median(off)) * 1e3


def test_continuous_time_not_worse_than_frame_level(rooftop):
    f = evaluate_offsets(rooftop.res.likelihoods["frame"], rooftop.truth, rooftop.ref.times)
    c = evaluate_offsets(rooftop.res.likelihoods["continuous"], rooftop.truth, rooftop.ref.times)
    # measured: continuous 23 ms vs frame-level 35 ms median |error| (with truth poses: 14 vs 28 ms)
    assert c["offset_err_median_ms"] <= f["offset_err_median_ms"]


def test_registration_error_against_truth(rooftop):
    ev = evaluate_poses(rooftop.res, rooftop.truth, rooftop.ref.T_map_world)
    # measured: map registration 0.115 m / 0.72 deg median (the deck leaves x, y, yaw weak; the initial
    # GNSS pose is off by speed x offset ~0.17 m); frame-to-frame 0.018 m / 0.125 deg
    assert ev["t_err_m_median"] < 0.2
    assert ev["rel_t_err_m_median"] < 0.04
    assert ev["rel_r_err_deg_median"] < 0.25


def test_flat_curve_is_not_informative(rooftop):
    ref = rooftop.ref
    sim = TimeSimilarity(ref, TimeConfig())
    # a "target frame" made only of base-map points: nothing dynamic, nothing to time
    pts = ref.basemap.points[:: max(len(ref.basemap.points) // 5000, 1)]
    pose = TargetPose(0, float(ref.times[5]), np.eye(4), None, pts, np.zeros(len(pts)), np.arange(len(pts)))
    for variant in ("frame", "continuous"):
        lk = sim.curve(pose, variant)
        assert not lk.informative and lk.n_target == 0
        assert "flat" in repr(lk)
    # a constant curve with many points is flat too
    x = np.arange(-0.6, 0.6001, 0.02)
    lk = summarise(0, 0.0, "continuous", x, np.full(len(x), 0.7), np.full(len(x), 100), 100, TimeConfig())
    assert not lk.informative and lk.contrast == 0.0


def test_peak_refinement_and_multimodality():
    cfg = TimeConfig()
    x = np.round(np.arange(-0.6, 0.6001, 0.005), 6)
    cost = np.minimum(((x - 0.1234) / 0.03) ** 2, 1.0) * 0.5 + 0.2
    lk = summarise(3, 10.0, "continuous", x, cost, np.full(len(x), 200), 200, cfg)
    assert lk.informative and not lk.multimodal
    assert abs(lk.offset - 0.1234) < 1e-3 and abs(lk.t_est - 10.1234) < 1e-3
    two = np.minimum(cost, np.minimum(((x + 0.3) / 0.03) ** 2, 1.0) * 0.5 + 0.21)
    lk2 = summarise(3, 10.0, "continuous", x, two, np.full(len(x), 200), 200, cfg)
    assert lk2.multimodal and abs(lk2.second_offset + 0.3) < 0.01
    assert isinstance(repr(lk2), str) and np.isfinite(lk2.log_likelihood()).all()


def _scene(t: float, rng) -> np.ndarray:
    """Ground + two walls (static) and a 1 x 1 x 1.8 m box moving at 4 m/s along x, sampled densely."""
    g = np.column_stack([rng.uniform(-10, 10, 6000), rng.uniform(-10, 10, 6000), np.zeros(6000)])
    w1 = np.column_stack([rng.uniform(-10, 10, 2000), np.full(2000, 10.0), rng.uniform(0, 3, 2000)])
    w2 = np.column_stack([np.full(2000, -10.0), rng.uniform(-10, 10, 2000), rng.uniform(0, 3, 2000)])
    box = rng.uniform([-0.5, -0.5, 0], [0.5, 0.5, 1.8], (3000, 3)) + [-5 + 4.0 * t, 2.0, 0]
    return np.vstack([g, w1, w2, box])


def test_paper_mode_picks_the_right_frame_on_an_easy_case():
    rng = np.random.default_rng(0)
    times = 100.0 + 0.1 * np.arange(13)
    ref = SimpleNamespace(times=times, frames=[SimpleNamespace(points=_scene(t - 100.0, rng)) for t in times])
    t_true = times[7]
    tgt = _scene(t_true - 100.0, np.random.default_rng(1))
    stamp = t_true - 0.23  # the target clock is 230 ms behind
    pose = TargetPose(0, stamp, np.eye(4), None, tgt, None, np.arange(len(tgt)))
    paper = PaperTimeGuarantee(ref, PaperConfig(registration=RegistrationConfig(voxel_size=0.2)))
    lk = paper.assign(pose)
    assert nearest_frame(times, np.array([lk.t_est]))[0] == 7
    assert abs(lk.offset - 0.23) < 1e-9 and lk.variant == "paper"


def test_evaluate_offsets_counts_assignment_and_z():
    truth = {"stamp": np.array([0.0, 1.0]), "offset_true": np.array([0.21, 0.33])}
    ref_times = np.arange(-1, 3, 0.1)
    lks = []
    for k, est in enumerate([0.215, 0.48]):
        lk = OffsetLikelihood(k, truth["stamp"][k], "continuous", np.zeros(3), np.zeros(3), offset=est, sigma=0.005)
        lk.informative = True
        lks.append(lk)
    ev = evaluate_offsets(lks, truth, ref_times)
    assert ev["assignment_rate_all"] == 0.5
    assert abs(ev["offset_err_median_ms"] - (5 + 150) / 2) < 1e-6


def test_deskew_and_twist_roundtrip():
    from lidar_fg.geometry import make_T

    T0 = make_T(t=[1.0, 2.0, 0.0])
    T1 = T0 @ make_T(t=[0.12, 0.0, 0.0])  # 1.2 m/s forward over 0.1 s
    tw = twists_from_poses(np.stack([T0, T1]), np.array([0.0, 0.1]))
    np.testing.assert_allclose(tw[0], [0, 0, 0, 1.2, 0, 0], atol=1e-9)
    p = np.array([[5.0, 0.0, 0.0]])  # seen 50 ms into the sweep -> 6 cm further ahead at the sweep start
    np.testing.assert_allclose(deskew(p, np.array([0.05]), tw[0]), [[5.06, 0.0, 0.0]], atol=1e-9)


def test_remap_degenerate_keeps_initial_pose_along_weak_directions():
    from lidar_fg.geometry import make_T

    info = np.diag([1e6, 1e6, 1.0, 1.0, 1.0, 1e6])  # roll, pitch, z strong; yaw, x, y weak
    T_init = np.eye(4)
    T_reg = make_T(t=[0.5, -0.4, 0.03])
    T = remap_degenerate(T_init, T_reg, info, 1e-3, 10.0)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.03], atol=1e-9)
