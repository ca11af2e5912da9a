"""Pose-time coupling: the registration's basin probe and where a navigated frame lies for a candidate offset."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.estimation import Navigation
from lidar_fg.estimation.coupling import placement
from lidar_fg.estimation.factors import FactorConfig
from lidar_fg.geometry import make_T
from lidar_fg.guarantee import PoseConfig, TargetPose, register_target_frame
from lidar_fg.registration import RegistrationResult, prepare
from lidar_fg.types import Frame, GnssSeries


def _corridor(rng: np.random.Generator, n: int = 20000) -> np.ndarray:
    """Two walls at x = +-3 m and a floor, 60 m long along y: x and z are constrained, y is not."""
    y = rng.uniform(-30, 30, n)
    side = rng.integers(0, 3, n)
    x = np.where(side == 0, -3.0, np.where(side == 1, 3.0, rng.uniform(-3, 3, n)))
    z = np.where(side == 2, 0.0, rng.uniform(0, 3, n))
    return np.column_stack([x, y, z]) + rng.normal(0, 0.005, (n, 3))


def test_probe_measures_what_the_registration_keeps_of_its_start():
    rng = np.random.default_rng(0)
    cfg = PoseConfig(probe_scales_information=True)
    map_cloud = prepare(_corridor(rng), cfg.registration)
    T_true = make_T(t=[0.0, 0.0, 1.5])
    frame = Frame(_corridor(rng, 8000) - T_true[:3, 3], 1_000_000_000, index=0)
    T_init = make_T(t=[0.15, 0.25, 1.5])  # 15 cm off across the corridor, 25 cm along it
    probes = np.array([[0.0, 0.3, 0.0], [0.3, 0.0, 0.0]])  # along (unconstrained) and across (constrained)
    pose = register_target_frame(map_cloud, frame, T_init, cfg, probe=probes)
    # across the corridor the registration converges from anywhere; along it, it keeps its start
    assert abs(pose.T_map_sensor[0, 3]) < 0.02 and pose.T_map_sensor[1, 3] == pytest.approx(0.25, abs=0.05)
    assert pose.retained[0] > 0.8 and pose.retained[1] < 0.1
    # no information left along the corridor, the information across it kept (scaled by (1 - r)^2)
    plain = register_target_frame(map_cloud, frame, T_init, cfg)
    I, I0 = pose.result.information[3:, 3:], plain.result.information[3:, 3:]
    assert I[1, 1] < 1e-6 * I0[1, 1]  # (the registered rotation tilts the probe axis in the body frame a hair)
    assert I[0, 0] == pytest.approx((1 - pose.retained[1]) ** 2 * I0[0, 0], rel=1e-6)
    np.testing.assert_array_equal(pose.probe, probes)
    # by default the probe only measures (the time match's placement uses it); the map factor keeps its information
    kept = register_target_frame(map_cloud, frame, T_init, PoseConfig(), probe=probes)
    np.testing.assert_allclose(kept.result.information, plain.result.information)
    np.testing.assert_allclose(kept.retained, pose.retained, atol=0.05)


def _pose(T: np.ndarray, info: np.ndarray, retained, probe) -> TargetPose:
    res = RegistrationResult(T, info, 0.9, 0.05, True, 5, 500, 1.0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    return TargetPose(0, 100.0, T, res, np.zeros((0, 3)), None, np.zeros(0, np.int64), 0.0, "",
                      np.asarray(retained, float), None if probe is None else np.asarray(probe, float))


def _along_x() -> Navigation:
    """GNSS: 2 m/s along x on GNSS time (x = 0 at t = 100 s), 2 cm."""
    t = np.arange(95.0, 105.0, 0.1)
    xyz = np.column_stack([2.0 * (t - 100.0), np.zeros_like(t), np.zeros_like(t)])
    return Navigation(gnss=GnssSeries(t, xyz, np.full(len(t), 0.02)), gnss_smooth_s=0.0)


def test_placement_follows_gnss_where_the_registration_kept_its_start():
    # the registered pose is 0.3 m ahead of where GNSS puts t = 100.0
    nav, fcfg = _along_x(), FactorConfig()
    T = make_T(t=[0.3, 0.05, 0.0])
    info = np.diag([1e4] * 3 + [1e4, 1e4, 1e4])  # sigma 1 cm per axis (before inflation 1)
    along, across = [0.3, 0.0, 0.0], [0.0, 0.3, 0.0]
    p = placement(_pose(T, info, [1.0, 0.0], [along, across]), nav, fcfg, 1.0, 0.5)
    for d in (-0.2, 0.0, 0.15):
        # along x the frame goes where GNSS is at 100 + d; across (y) the registration stays
        np.testing.assert_allclose(p.at(d), [2.0 * d - 0.3, 0.0, 0.0], atol=1e-9)
    s = 0.02 * fcfg.gnss_sigma_inflation
    assert p.covariance[0, 0] == pytest.approx(s**2) and p.covariance[1, 1] == pytest.approx(1e-4, rel=1e-3)
    # half retained: half way between the two, variance blended
    p = placement(_pose(T, info, [0.4, 0.0], [along, across]), nav, fcfg, 1.0, 0.5)
    np.testing.assert_allclose(p.at(0.0), [0.4 * -0.3, 0.0, 0.0], atol=1e-9)
    assert p.covariance[0, 0] == pytest.approx(0.6**2 * 1e-4 + 0.4**2 * s**2, rel=1e-3)
    # not probed (a fixed target) or no GNSS: no placement, the registered pose as it is
    assert placement(_pose(T, info, [], None), nav, fcfg, 1.0, 0.5) is None
    assert placement(_pose(T, info, [1.0, 0.0], [along, across]), Navigation(), fcfg, 1.0, 0.5) is None


def test_coarse_offset_finds_the_clock_where_the_frames_fit_the_map():
    """Frames of a target driving at 5 m/s past random poles, stamped 0.3 s early: placed by GNSS at stamp + d
    they fit the map only at d = 0.3 s (the raw stamp puts them 1.5 m off)."""
    from lidar_fg.estimation.coupling import coarse_offset

    rng = np.random.default_rng(1)
    poles = np.column_stack([rng.uniform(-8, 8, 60), rng.uniform(-40, 40, 60)])
    map_pts = np.vstack([np.column_stack([np.repeat(poles, 30, 0) + rng.normal(0, 0.05, (1800, 2)),
                                          rng.uniform(0, 3, 1800)]),
                         np.column_stack([rng.uniform(-8, 8, 4000), rng.uniform(-40, 40, 4000), np.zeros(4000)])])
    t = np.arange(0.0, 6.0, 0.1)
    gnss = GnssSeries(t, np.column_stack([np.zeros_like(t), 5.0 * (t - 3.0), np.zeros_like(t)]), np.full(len(t), 0.02))
    nav = Navigation(gnss=gnss, gnss_smooth_s=0.0)
    offset = 0.3
    stamps = np.arange(1.0, 4.0, 0.1) - offset
    frames = []
    for s in stamps:
        p = np.array([0.0, 5.0 * (s + offset - 3.0), 0.0])
        near = map_pts[np.linalg.norm(map_pts[:, :2] - p[:2], axis=1) < 15]
        frames.append(Frame(near - p, int(round(s * 1e9))))
    co = coarse_offset(map_pts, frames, stamps, nav, (-0.6, 0.6))
    assert co.offset == pytest.approx(offset, abs=0.021) and co.contrast > 0.2 and len(co.frames) == 8
    # without navigation there is nothing to place the frames with
    assert np.isnan(coarse_offset(map_pts, frames, stamps, Navigation(), (-0.6, 0.6)).offset)


def test_fused_placement_follows_gnss_where_the_registration_is_weak():
    # the registration constrains y to 1 mm but x only to 1 m (a deck along the track)
    nav, fcfg = _along_x(), FactorConfig()
    T = make_T(t=[0.3, 0.05, 0.0])
    info = np.diag([1e4] * 3 + [1.0, 1e6, 1e6])
    pose = _pose(T, info, [], None)
    assert placement(pose, nav, fcfg, 1.0, 0.5) is None  # without probes only when asked to fuse
    p = placement(pose, nav, fcfg, 1.0, 0.5, fuse=True)
    s2 = (0.02 * fcfg.gnss_sigma_inflation) ** 2
    w_x, w_y = 1.0 / (1.0 + s2), 1e-6 / (1e-6 + s2)  # C_r (C_r + C_g)^-1 per axis
    for d in (-0.2, 0.0, 0.15):
        np.testing.assert_allclose(p.at(d), [w_x * (2.0 * d - 0.3), w_y * -0.05, 0.0], atol=1e-5)  # regularised inverse
    # the fused variance is the smaller of the two, per axis: 1 / (1 / C_r + 1 / C_g)
    assert p.covariance[0, 0] == pytest.approx(1.0 / (1.0 + 1.0 / s2), rel=1e-4)
    assert p.covariance[1, 1] == pytest.approx(1.0 / (1e6 + 1.0 / s2), rel=1e-4)
    assert placement(pose, Navigation(), fcfg, 1.0, 0.5, fuse=True) is None  # no GNSS


def test_basin_correction_undoes_the_kept_start_and_widens_the_information():
    """x = (1 - r) x_true + r x_init along each probe: the corrected registration is x_true, its information along
    the probe scaled by (1 - r)^2; beyond max_retained no shift and (almost) no information (a rotated sensor: the
    probes are map-frame, the information body-frame)."""
    from lidar_fg.guarantee.position import basin_corrected, position_covariance

    R = Rotation.from_euler("z", 60.0, degrees=True).as_matrix()
    x_true, x_init, r = np.array([5.0, -2.0, 1.0]), np.array([5.8, -1.7, 1.0]), np.array([0.4, 0.1])
    U = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    x_reg = x_true + (r[:, None] * U * ((x_init - x_true) @ U.T)[:, None]).sum(axis=0)
    T_reg, T_init = make_T(R=R, t=x_reg), make_T(R=R, t=x_init)
    info = np.diag([1e4, 1e4, 1e4, 400.0, 900.0, 2500.0])
    pose = _pose(T_reg, info, r, 0.3 * U)
    pose.T_init = T_init
    T, info_c = basin_corrected(pose, info, max_retained=0.5)
    np.testing.assert_allclose(T[:3, 3], x_true, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], R)
    C0, C = position_covariance(info, R), position_covariance(info_c, R)
    for u, ri in zip(U, r, strict=True):
        assert u @ C @ u == pytest.approx(u @ C0 @ u / (1 - ri) ** 2, rel=1e-5)  # (position_covariance regularises)
    z = np.array([0.0, 0.0, 1.0])
    assert z @ C @ z == pytest.approx(z @ C0 @ z, rel=1e-5)
    # a basin too flat for the linear model: the registration stays, its sigma along the probe 50x wider
    pose.retained = np.array([0.9, 0.1])
    T, info_c = basin_corrected(pose, info, max_retained=0.5)
    C = position_covariance(info_c, R)
    assert (T[:3, 3] - x_reg) @ U[0] == pytest.approx(0.0, abs=1e-12)
    assert np.sqrt(U[0] @ C @ U[0]) == pytest.approx(50 * np.sqrt(U[0] @ C0 @ U[0]), rel=1e-3)
    # without probes or a start: unchanged
    pose.T_init = None
    T, info_c = basin_corrected(pose, info, max_retained=0.5)
    np.testing.assert_array_equal(T, T_reg)
    np.testing.assert_array_equal(info_c, info)
