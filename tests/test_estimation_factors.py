"""Custom factors of lidar_fg.estimation.factors: analytic Jacobians against central differences, zero residual
at the truth, the AHRS covariance mapping, and the Kalman clock tracker's NIS gate."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.estimation.factors import (
    PPM,
    B,
    D,
    FactorBuilder,
    FactorConfig,
    L,
    M,
    O,
    S,
    X,
    clock_process_error,
    gnss_error,
    rig_error,
    rpy_to_body_jacobian,
    time_match_error,
    time_match_shared_error,
)
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.geometry import T_from_rpy
from lidar_fg.types import GnssSeries

EPS = 1e-6


def _perturb(values: gtsam.Values, key: int, i: int, h: float) -> gtsam.Values:
    v = gtsam.Values(values)
    sym = chr(gtsam.Symbol(key).chr())
    if sym == "x":
        d = np.zeros(6)
        d[i] = h
        v.update(key, values.atPose3(key).retract(d))
    elif sym == "l":
        p = values.atPoint3(key).copy()
        p[i] += h
        v.erase(key)
        v.insertPoint3(key, p)
    else:
        v.update(key, values.atDouble(key) + h)
    return v


def _dim(key: int) -> int:
    return {"x": 6, "l": 3}.get(chr(gtsam.Symbol(key).chr()), 1)


def check_jacobians(error_fn, keys: list[int], values: gtsam.Values, tol: float = 1e-6) -> None:
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), keys, error_fn)
    H = [None] * len(keys)
    r0 = error_fn(factor, values, H)
    for j, key in enumerate(keys):
        num = np.zeros((len(r0), _dim(key)))
        for i in range(_dim(key)):
            rp = error_fn(factor, _perturb(values, key, i, EPS), None)
            rm = error_fn(factor, _perturb(values, key, i, -EPS), None)
            num[:, i] = (rp - rm) / (2 * EPS)
        np.testing.assert_allclose(H[j], num, atol=tol, rtol=1e-5, err_msg=f"key {gtsam.Symbol(key)}")


def _nav(seed: int = 0) -> Navigation:
    rng = np.random.default_rng(seed)
    t = 100.0 + np.arange(0, 20, 0.1)
    xyz = np.column_stack([3.0 * np.sin(0.3 * t), 8.0 * t - 800, 0.2 * np.cos(t)]) + rng.normal(0, 0.01, (len(t), 3))
    return Navigation(gnss=GnssSeries(t, xyz, np.full(len(t), 0.02)), lever_arm_sensor=np.array([0.1, -0.2, 0.29]))


def _pose(seed: int) -> gtsam.Pose3:
    rng = np.random.default_rng(seed)
    return gtsam.Pose3(T_from_rpy(*rng.uniform(-0.5, 0.5, 2), rng.uniform(-3, 3), t=rng.normal(0, 5, 3)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gnss_factor_jacobians(seed: int) -> None:
    nav = _nav(seed)
    v = gtsam.Values()
    v.insert(X(3), _pose(seed))
    v.insert(O(3), 0.2137 + 0.01 * seed)  # t = 105.2137...: inside a segment, away from knots
    check_jacobians(gnss_error(105.0, nav), [X(3), O(3)], v)


def test_gnss_factor_zero_at_truth() -> None:
    lever = np.array([0.0, 0.0, 0.29])
    t = np.arange(0, 10, 0.1)
    T_true = T_from_rpy(0.02, -0.01, 0.7, t=[1.0, 2.0, 3.0])
    p_ant = T_true[:3, 3] + T_true[:3, :3] @ lever
    vel = np.array([1.2, 0.0, 0.0])
    gnss = GnssSeries(t, p_ant + np.outer(t - 5.0, vel), np.full(len(t), 0.02))
    nav = Navigation(gnss=gnss, lever_arm_sensor=lever, gnss_smooth_s=0.0)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T_true))
    v.insert(O(0), 0.3)
    f = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [X(0), O(0)], gnss_error(4.7, nav))
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)
    v.update(O(0), 0.31)  # 10 ms later the track has moved 1.2 cm along x
    np.testing.assert_allclose(f.unwhitenedError(v), [-0.012, 0, 0], atol=1e-12)


@pytest.mark.parametrize("estimate_offset", [False, True])
def test_rig_factor_jacobians(estimate_offset: bool) -> None:
    v = gtsam.Values()
    v.insert(X(5), _pose(7))
    v.insert(O(5), -0.31)
    vel = np.array([7.5, -1.0, 0.1])
    if estimate_offset:
        v.insertPoint3(L(0), np.array([0.2, -0.1, -0.7]))
        fn, keys = rig_error(50.0, 49.74, np.array([1.0, 2.0, 0.5]), vel, None), [X(5), O(5), L(0)]
    else:
        fn, keys = rig_error(50.0, 49.74, np.array([1.0, 2.0, 0.5]), vel, np.array([0.1, 0.0, -0.8])), [X(5), O(5)]
    check_jacobians(fn, keys, v)


def test_rig_factor_zero_at_truth() -> None:
    T = T_from_rpy(0.0, 0.0, 0.4, t=[10.0, 20.0, 1.5])
    b = np.array([0.1, 0.0, -0.8])
    vel = np.array([1.2, 0.3, 0.0])
    t_k, t_c = 100.05, 100.02  # true frame time, reference observation time
    c = T[:3, 3] + T[:3, :3] @ b + vel * (t_c - t_k)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T))
    v.insert(O(0), 0.25)
    f = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [X(0), O(0)], rig_error(t_k - 0.25, t_c, c, vel, b))
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)


@pytest.mark.parametrize("systematic", [False, True])
def test_time_match_on_pose_jacobians(systematic: bool) -> None:
    v = gtsam.Values()
    v.insert(O(4), 0.137)
    v.insert(X(4), _pose(3))
    keys = [O(4), X(4)]
    if systematic:
        v.insert(S(0), 0.013)
        keys.append(S(0))
    check_jacobians(time_match_error(0.1, np.array([0.5, -0.3, 0.1]), np.array([1.0, 2.0, 0.3])), keys, v)


def test_time_match_shared_error_jacobians() -> None:
    v = gtsam.Values()
    v.insert(O(4), 0.137)
    v.insert(S(1), -0.02)
    check_jacobians(time_match_shared_error(0.1), [O(4), S(1)], v)


def test_an_uncoupled_match_shares_its_segments_systematic() -> None:
    """A fixed target's match (no GNSS: not coupled) with a pose gradient gets the segment's S(j) too: the offset
    sigma of one match grows by the prior (2 cm x |J| 0.8 s/m = 16 ms) in quadrature."""
    b = FactorBuilder(FactorConfig(time_match_systematic_m=0.02))
    J, p0 = np.array([0.8, 0.0, 0.0]), np.zeros(3)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(b.time_match(0, 0.10, 0.01, None, None, S(0)))
    g.add(b.systematic_prior(S(0), J))
    v.insert(O(0), 0.0)
    v.insert(S(0), 0.0)
    r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    assert r.atDouble(O(0)) == pytest.approx(0.10, abs=1e-6)
    assert np.sqrt(gtsam.Marginals(g, r).marginalCovariance(O(0))[0, 0]) == pytest.approx(np.hypot(0.01, 0.016),
                                                                                         rel=1e-3)
    m = FrameMeasurements(frame=0, stamp=100.0, offset_peak=0.1, offset_sigma=0.01, offset_informative=True,
                          offset_pose_gradient=J, offset_position=p0)
    assert b.shares_systematic(m) and not b.coupled_match(m, 0.0)


def test_time_match_on_pose_follows_the_position() -> None:
    """A match made with the sensor at p0 (peak 0.10 s, gradient 0.8 s/m along x): with the pose held 5 cm further
    along x the offset is 0.10 + 0.8 * 0.05 = 0.14 s; with the shared systematic S free (prior 2 cm of surface,
    |J| 2 cm = 16 ms) the offset's sigma grows by that in quadrature."""
    p0, J = np.array([3.0, 4.0, 0.5]), np.array([0.8, 0.0, 0.0])
    b = FactorBuilder(FactorConfig(time_match_on_pose=True, time_match_systematic_m=0.02), _nav())
    assert b.couples_time_to_pose(105.0)  # _nav moves at ~8 m/s
    assert not FactorBuilder(FactorConfig()).couples_time_to_pose(105.0)  # no GNSS: a prior on O(k)
    t = 100.0 + np.arange(0, 20, 0.1)
    parked = Navigation(gnss=GnssSeries(t, np.tile([5.0, 6.0, 0.5], (len(t), 1)), np.full(len(t), 0.02)))
    assert not FactorBuilder(FactorConfig(), parked).couples_time_to_pose(105.0)  # standing still: its clock does
    # not move its pose
    sigmas = []
    for key in (None, S(0)):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        T = gtsam.Pose3(gtsam.Rot3(), p0 + [0.05, 0.0, 0.0])
        g.add(gtsam.PriorFactorPose3(X(0), T, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        g.add(b.time_match(0, 0.10, 0.01, J, p0, key))
        v.insert(X(0), T)
        v.insert(O(0), 0.0)
        if key is not None:
            g.add(b.systematic_prior(key, J))
            v.insert(key, 0.0)
        r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
        assert r.atDouble(O(0)) == pytest.approx(0.14, abs=1e-6)
        sigmas.append(np.sqrt(gtsam.Marginals(g, r).marginalCovariance(O(0))[0, 0]))
    assert sigmas[0] == pytest.approx(0.01, rel=1e-3)
    assert sigmas[1] == pytest.approx(np.hypot(0.01, 0.8 * 0.02), rel=1e-3)


def test_map_bias_shared_by_a_segment() -> None:
    """With the registration bias M(j) the map factor measures M(j)^-1 X(k): at M = identity it is the plain map
    prior; frames of one segment (10 m along the GNSS track) share M(0), the next segment gets M(1); its prior is the
    mean of the middle half (by trace) of the segment's registration covariances."""
    nav = _nav()  # about 8 m/s
    b = FactorBuilder(FactorConfig(map_bias_segment_m=10.0), nav)
    assert nav.track.arc_length(100.0) == 0.0
    d = np.linalg.norm(np.diff(nav.track.xyz[:6], axis=0), axis=1).sum()
    assert nav.track.arc_length(100.5) == pytest.approx(d, rel=1e-9) and 3.5 < d < 4.5
    assert b.map_bias_key(100.5) == M(0) and b.map_bias_key(102.0) == M(1)
    assert FactorBuilder(FactorConfig(), Navigation()).map_bias_key(100.5) is None  # no GNSS: the clock moves no pose
    off = FactorConfig(map_bias_from_registration=False)
    assert FactorBuilder(off, nav).map_bias_key(100.5) is None and not FactorBuilder(off, nav).models_map_bias
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # one registration turned: axes must not mix
    covs = [np.diag([0.01**2, 0.04**2, 0.01]), R @ np.diag([0.02**2, 0.08**2, 0.01]) @ R.T,
            np.diag([0.5**2, 1.0, 0.01]), np.diag([1e-6, 1e-6, 1e-6])]  # the largest and the smallest are trimmed
    prior = b.map_bias_prior(M(0), covs)
    np.testing.assert_allclose(prior.noiseModel().covariance()[3:, 3:], (covs[0] + covs[1]) / 2, rtol=1e-9, atol=1e-15)
    with pytest.raises(ValueError, match="no registration covariance"):
        b.map_bias_prior(M(0), [])
    T, info = _pose(2), np.diag([1e4] * 3 + [400.0] * 3)
    v = gtsam.Values()
    v.insert(X(0), _pose(5))
    v.insert(M(0), gtsam.Pose3())
    plain = b.map_prior(0, T.matrix(), info).error(v)
    assert b.map_prior(0, T.matrix(), info, M(0)).error(v) == pytest.approx(plain, rel=1e-9)


def test_clock_process_jacobians_and_covariance() -> None:
    v = gtsam.Values()
    for key, val in [(B(0), 0.1), (D(0), 12.0), (B(1), 0.1 + 12.0 * PPM * 0.1), (D(1), 12.5)]:
        v.insert(key, val)
    check_jacobians(clock_process_error(0.1), [B(0), D(0), B(1), D(1)], v)
    f = FactorBuilder().clock_process(1, 0.1)
    np.testing.assert_allclose(f.unwhitenedError(v), [0.0, 0.5], atol=1e-15)


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (0.3, -0.2, 2.5), (-0.5, 0.6, -1.0)])
def test_rpy_to_body_jacobian(rpy: tuple[float, float, float]) -> None:
    rpy = np.array(rpy)
    R0 = Rotation.from_euler("ZYX", rpy[::-1])
    num = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = EPS
        Rp = Rotation.from_euler("ZYX", (rpy + d)[::-1])
        Rm = Rotation.from_euler("ZYX", (rpy - d)[::-1])
        num[:, i] = ((R0.inv() * Rp).as_rotvec() - (R0.inv() * Rm).as_rotvec()) / (2 * EPS)
    np.testing.assert_allclose(rpy_to_body_jacobian(rpy), num, atol=1e-8)


def test_ahrs_factor_matches_attitude() -> None:
    from lidar_fg.types import AhrsSeries

    stamps = np.arange(0, 2, 0.02)
    rpy_deg = np.tile([2.0, -1.0, 30.0], (len(stamps), 1))
    nav = Navigation(ahrs=AhrsSeries(stamps, rpy_deg, np.full(len(stamps), 1.0)))
    f = FactorBuilder(nav=nav).ahrs(0, 1.01)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T_from_rpy(*np.radians([2.0, -1.0, 30.0]), t=[5, 5, 5])))
    assert f.error(v) < 1e-12
    v.update(X(0), gtsam.Pose3(T_from_rpy(*np.radians([2.0, -1.0, 31.0]))))
    assert f.error(v) == pytest.approx(0.5, rel=0.02)  # 1 deg yaw error at 1 deg sigma: 0.5 * 1^2


def test_clock_tracker_gates_by_nis() -> None:
    c = ClockConfig(jitter_sigma=0.002)
    kf = ClockTracker(c)
    rng = np.random.default_rng(0)
    for k in range(5):  # acquisition: the first lock after 3 consistent matches
        kf.predict(10.0 + 0.1 * k)
        g = kf.gate(0.25 + rng.normal(0, 0.003), 0.003)
    assert g.accepted and kf.n_matches >= 1
    pred = kf.predict(10.6)
    assert pred.window[0] < 0.25 < pred.window[1]
    nis_expected = (0.25 + 0.05 - pred.offset) ** 2 / (kf.kf.P[0, 0] + 0.003**2 + 0.002**2)
    g = kf.gate(0.30, 0.003)  # a match 50 ms off: rejected, state unchanged
    assert not g.accepted
    assert g.nis == pytest.approx(nis_expected, rel=1e-9)
    assert kf.bias == pytest.approx(pred.offset)


def test_dense_marginals_equal_gtsams_and_survive_an_ill_conditioned_graph() -> None:
    """DenseMarginals (the smoother's fallback) gives gtsam.Marginals' covariances on a graph both can invert, and
    covariances on one whose information spans beyond double precision, where the sparse Cholesky gives up."""
    from lidar_fg.estimation.smoother import DenseMarginals

    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose3(X(0), _pose(1), gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.01] * 3, [0.1] * 3])))
    g.add(gtsam.BetweenFactorPose3(X(0), X(1), _pose(2), gtsam.noiseModel.Isotropic.Sigma(6, 0.05)))
    g.add(gtsam.PriorFactorDouble(O(0), 0.1, gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
    g.add(gtsam.BetweenFactorDouble(O(0), O(1), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.02)))
    v.insert(X(0), _pose(1))
    v.insert(X(1), _pose(1).compose(_pose(2)))
    v.insert(O(0), 0.1)
    v.insert(O(1), 0.1)
    sparse, dense = gtsam.Marginals(g, v), DenseMarginals.of(g, v)
    for key in (X(0), X(1), O(0), O(1)):
        np.testing.assert_allclose(dense.marginalCovariance(key), sparse.marginalCovariance(key), rtol=1e-8, atol=1e-14)
    # a chain whose level rests on a weak prior beside stiff links (a clock without evidence: its level on the prior,
    # every step tied; scaled, its information spans 6e-11 of its largest, which gtsam's Cholesky refuses)
    g2, v2 = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g2.add(gtsam.PriorFactorDouble(O(0), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    for k in range(1, 40):
        g2.add(gtsam.BetweenFactorDouble(O(k - 1), O(k), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 1e-4)))
    for k in range(40):
        v2.insert(O(k), 0.0)
    with pytest.raises(RuntimeError):
        gtsam.Marginals(g2, v2)
    dense = DenseMarginals.of(g2, v2)
    assert dense is not None
    assert np.sqrt(dense.marginalCovariance(O(20))[0, 0]) == pytest.approx(1.0, rel=1e-3)
