"""Synthetic harness: ground-truth trajectories, a target clock and noisy measurements with known covariances.

The estimator's tests and benchmark feed it these instead of the pipeline's (errors against the truth:
:func:`lidar_fg.metrics.estimation.evaluate_estimates`). Everything is drawn
from a seed. The clock is the simulator's (:class:`lidar_fg.sim.clocks.TargetClock`): ``offset_true =
offset(t_k) - e_k`` with white stamping jitter ``e_k``, drift, NTP steps. Measurements follow the models
the factors assume, with the covariances they are given, so the NEES checks whether the estimator's
sigmas are honest (not whether the real registration's are):

* map registration ``T_true exp(xi)``, ``xi ~ N(0, Sigma)``, Sigma varying per frame, information = Sigma^-1;
* odometry ``(T_{k-1}^-1 T_k) exp(xi)``;
* time match ``offset_true + N(0, sigma^2)``, a fraction of them wrong by 20-300 ms (outliers);
* rig observations: the reference sees the rig centroid ``p + R b`` at its own frame times;
* GNSS antenna positions on true time (white or Gauss-Markov noise), AHRS roll/pitch/yaw on the target clock;
* outages: frame ranges without map registration, time match and rig observation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from lidar_fg.config import Config
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.geometry import invert, rpy_from_T
from lidar_fg.sim.clocks import TargetClock
from lidar_fg.sim.navigation import gauss_markov
from lidar_fg.types import AhrsSeries, GnssSeries

MOTIONS = ("walk", "car", "fixed")


@dataclass
class SyntheticConfig(Config):
    motion: str = "walk"  # walk (1.2 m/s), car (8 m/s), fixed
    n_frames: int = 300
    rate_hz: float = 10.0
    seed: int = 0
    offset0: float | None = None  # s; None: drawn in +/- 0.5 s
    drift_ppm: float | None = None  # None: drawn in +/- 50 ppm
    jitter_sigma: float = 2e-3  # s
    ntp_steps: tuple[tuple[float, float], ...] = ()  # (seconds after the first frame, step size s)
    map_rate: float = 1.0  # fraction of frames with a map registration
    map_sigma_trans: float = 0.03  # m (scaled per frame by U(0.6, 1.6))
    map_sigma_rot_deg: float = 0.1
    odom_rate: float = 1.0
    odom_sigma_trans: float = 0.005
    odom_sigma_rot_deg: float = 0.03
    match_rate: float = 1.0  # fraction of frames with an informative time match
    match_sigma: tuple[float, float] = (0.002, 0.005)  # s, drawn per frame
    match_sigma_reported: float = 1.0  # the match reports this x its true sigma (< 1: over-confident matches)
    outlier_rate: float = 0.05
    outlier_range: tuple[float, float] = (0.02, 0.3)  # s, |error| of a wrong match
    gnss: bool = True
    gnss_rate_hz: float = 10.0
    gnss_sigma_h: float = 0.02
    gnss_sigma_v: float = 0.04
    gnss_corr_time: float = 0.0  # s; 0: white noise
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.29)
    ahrs: bool = True
    ahrs_rate_hz: float = 50.0
    ahrs_sigma_roll_pitch_deg: float = 0.3
    ahrs_sigma_yaw_deg: float = 1.0
    rig_rate: float = 0.0  # fraction of frames with a reference observation of the rig
    rig_sigma: float = 0.05  # m, horizontal
    rig_offset_sensor: tuple[float, float, float] = (0.1, 0.0, -0.8)  # rig centroid in the sensor frame
    reference_rate_hz: float = 10.0
    outages: tuple[tuple[int, int], ...] = ()  # [first, last) frame ranges without reference data
    drop_rate: float = 0.0

    choices = {"motion": MOTIONS}


class Trajectory:
    """``T_map_sensor(t)`` of a walking person, a car or a fixed scanner (dense grid, interpolated)."""

    def __init__(self, motion: str, t0: float, duration: float, rng: np.random.Generator):
        self.motion = motion
        self.t0 = t0
        self.t = t0 + np.arange(0.0, duration + 2.0, 1e-3) - 1.0
        tt = self.t - t0
        ph = rng.uniform(0, 2 * np.pi, 4)
        if motion == "fixed":
            yaw = np.full_like(tt, rng.uniform(-np.pi, np.pi))
            speed = np.zeros_like(tt)
            self.rp = lambda t: (np.full_like(t, 0.01), np.full_like(t, -0.02))
            z0 = 2.0
        elif motion == "walk":
            yaw = 0.6 * np.sin(0.15 * tt + ph[0]) + 0.04 * tt
            speed = 1.2 + 0.1 * np.sin(2 * np.pi * 0.9 * tt + ph[1])
            self.rp = lambda t: (0.02 * np.sin(2 * np.pi * 0.9 * (t - t0) + ph[2]),
                                 0.015 * np.sin(2 * np.pi * 1.8 * (t - t0) + ph[3]) + 0.05)
            z0 = 1.6
        else:
            yaw = 0.5 * np.sin(0.05 * tt + ph[0])
            speed = 8.0 + 0.5 * np.sin(0.1 * tt + ph[1])
            self.rp = lambda t: (0.005 * np.sin(0.3 * (t - t0) + ph[2]), 0.01 * np.sin(0.2 * (t - t0) + ph[3]))
            z0 = 2.0
        v = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], 1)
        xy = np.vstack([np.zeros((1, 2)), np.cumsum(0.5 * (v[1:] + v[:-1]) * 1e-3, axis=0)])
        bob = 0.02 * np.sin(2 * np.pi * 1.8 * tt) if motion == "walk" else 0.0
        self.xyz = np.column_stack([xy + rng.uniform(-20, 20, 2), z0 + bob + 0 * tt])
        self.yaw = yaw

    def T_at(self, t: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        xyz = np.stack([np.interp(t, self.t, self.xyz[:, i]) for i in range(3)], 1)
        yaw = np.interp(t, self.t, self.yaw)
        roll, pitch = self.rp(t)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        T[:, :3, 3] = xyz
        return T


@dataclass
class SyntheticSequence:
    cfg: SyntheticConfig
    frames: list[FrameMeasurements]
    nav: Navigation
    clock: TargetClock
    trajectory: Trajectory
    t_true: np.ndarray  # (N,) true time of each frame
    offset_true: np.ndarray  # (N,)
    T_true: np.ndarray  # (N, 4, 4) T_map_sensor
    outlier: np.ndarray  # (N,) bool, the frame's time match is wrong
    in_outage: np.ndarray  # (N,) bool
    reference_times: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    @property
    def stamps(self) -> np.ndarray:
        return np.array([f.stamp for f in self.frames])


def _exp(xi: np.ndarray) -> np.ndarray:
    return gtsam.Pose3.Expmap(xi).matrix()


def make_sequence(cfg: SyntheticConfig | None = None) -> SyntheticSequence:
    """Draw a synthetic sequence from ``cfg`` (deterministic from ``cfg.seed``)."""
    cfg = cfg or SyntheticConfig()
    rng = np.random.default_rng(cfg.seed)
    period = 1.0 / cfg.rate_hz
    t_begin = 1000.0 + rng.uniform(0, 1)
    n_sweeps = int(np.ceil(cfg.n_frames / (1 - cfg.drop_rate))) + 5 if cfg.drop_rate > 0 else cfg.n_frames
    duration = n_sweeps * period + 1.0
    offset0 = rng.uniform(-0.5, 0.5) if cfg.offset0 is None else cfg.offset0
    drift = (rng.uniform(-50, 50) if cfg.drift_ppm is None else cfg.drift_ppm) * 1e-6
    clock = TargetClock(t_begin, float(offset0), float(drift), cfg.jitter_sigma,
                        [(t_begin + dt, size) for dt, size in cfg.ntp_steps])
    traj = Trajectory(cfg.motion, t_begin, duration + 1.0, rng)

    t_sweeps = t_begin + np.arange(n_sweeps) * (period / (1.0 - drift))
    if cfg.drop_rate > 0:
        t_sweeps = t_sweeps[rng.uniform(size=n_sweeps) >= cfg.drop_rate]
    t_true = t_sweeps[: cfg.n_frames]
    n = len(t_true)
    jitter = rng.normal(0.0, cfg.jitter_sigma, n)
    stamps = clock.reading(t_true) + jitter
    order_ok = np.all(np.diff(stamps) > 0)
    if not order_ok:
        raise ValueError("synthetic stamps do not increase (jitter/step too large for the frame rate)")
    offset_true = t_true - stamps
    T_true = traj.T_at(t_true)

    in_outage = np.zeros(n, dtype=bool)
    for a, b in cfg.outages:
        in_outage[a:b] = True
    ref_t0 = t_begin + rng.uniform(0, 1.0 / cfg.reference_rate_hz)
    ref_times = ref_t0 + np.arange(int(duration * cfg.reference_rate_hz) + 2) / cfg.reference_rate_hz
    b_rig = np.asarray(cfg.rig_offset_sensor, dtype=np.float64)

    frames, outlier = [], np.zeros(n, dtype=bool)
    s_rot_map, s_rot_odom = np.radians(cfg.map_sigma_rot_deg), np.radians(cfg.odom_sigma_rot_deg)
    for k in range(n):
        m = FrameMeasurements(frame=k, stamp=float(stamps[k]))
        if not in_outage[k] and rng.uniform() < cfg.map_rate:
            sig = np.r_[np.full(3, s_rot_map), np.full(3, cfg.map_sigma_trans)] * rng.uniform(0.6, 1.6, 6)
            m.T_map_sensor = T_true[k] @ _exp(rng.normal(size=6) * sig)
            m.map_information = np.diag(1.0 / sig**2)
        if k > 0 and rng.uniform() < cfg.odom_rate:
            sig = np.r_[np.full(3, s_rot_odom), np.full(3, cfg.odom_sigma_trans)] * rng.uniform(0.6, 1.6, 6)
            m.T_prev_curr = invert(T_true[k - 1]) @ T_true[k] @ _exp(rng.normal(size=6) * sig)
            m.odom_information = np.diag(1.0 / sig**2)
        if not in_outage[k] and rng.uniform() < cfg.match_rate:
            sigma = rng.uniform(*cfg.match_sigma)
            if rng.uniform() < cfg.outlier_rate:
                outlier[k] = True
                peak = offset_true[k] + rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.outlier_range)
            else:
                peak = offset_true[k] + rng.normal(0.0, sigma)
            m.offset_peak, m.offset_informative = float(peak), True
            m.offset_sigma = float(sigma * cfg.match_sigma_reported)
        if not in_outage[k] and cfg.rig_rate > 0 and rng.uniform() < cfg.rig_rate:
            t_c = float(ref_times[np.argmin(np.abs(ref_times - t_true[k]))])
            T_c = traj.T_at(t_c)[0]
            c = T_c[:3, 3] + T_c[:3, :3] @ b_rig
            c[:2] += rng.normal(0.0, cfg.rig_sigma, 2)
            m.rig_observations = [(t_c, c, cfg.rig_sigma)]
        frames.append(m)

    lever = np.asarray(cfg.lever_arm, dtype=np.float64)
    gnss = ahrs = None
    t0, t1 = t_true[0] - 1.0, t_true[-1] + 1.0
    if cfg.gnss:
        dtg = 1.0 / cfg.gnss_rate_hz
        tg = np.arange(np.ceil(t0 / dtg), np.floor(t1 / dtg) + 1) * dtg
        Tg = traj.T_at(tg)
        ant = Tg[:, :3, 3] + Tg[:, :3, :3] @ lever
        sig = np.array([cfg.gnss_sigma_h, cfg.gnss_sigma_h, cfg.gnss_sigma_v])
        if cfg.gnss_corr_time > 0:
            noise = gauss_markov(rng, len(tg), dtg, cfg.gnss_corr_time, sig)
        else:
            noise = rng.normal(size=(len(tg), 3)) * sig
        gnss = GnssSeries(tg, ant + noise, np.full(len(tg), cfg.gnss_sigma_h))
    if cfg.ahrs:
        ta = t0 + np.arange(int((t1 - t0) * cfg.ahrs_rate_hz)) / cfg.ahrs_rate_hz
        Ta = traj.T_at(ta)
        rpy = np.degrees(rpy_from_T(Ta))
        sig = np.array([cfg.ahrs_sigma_roll_pitch_deg, cfg.ahrs_sigma_roll_pitch_deg, cfg.ahrs_sigma_yaw_deg])
        rpy = rpy + rng.normal(size=rpy.shape) * sig
        sa = clock.reading(ta)
        keep = np.concatenate([[True], np.diff(sa) > 0]) & (np.maximum.accumulate(sa) <= sa)
        ahrs = AhrsSeries(sa[keep], rpy[keep], np.full(int(keep.sum()), cfg.ahrs_sigma_yaw_deg))
    nav = Navigation(gnss=gnss, lever_arm_sensor=lever, ahrs=ahrs)
    return SyntheticSequence(cfg, frames, nav, clock, traj, t_true, offset_true, T_true, outlier, in_outage, ref_times)
