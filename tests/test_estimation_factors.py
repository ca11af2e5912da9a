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
    L,
    O,
    X,
    clock_process_error,
    gnss_error,
    rig_error,
    rpy_to_body_jacobian,
)
from lidar_fg.estimation.measurements import Navigation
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
