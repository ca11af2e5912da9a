"""Every factor of the estimation model (``docs/design.md`` section 4), built in one place for both modes.

Variables per target frame ``k`` (``gtsam.symbol_shorthand`` keys):

* ``X(k)``  Pose3 ``T_map_sensor`` at the instant the stamp marks;
* ``O(k)``  the frame's clock offset (s): true time ``t_k = s_k + O(k)``;
* ``B(k)``  the smooth clock bias (s) and ``D(k)`` its drift, in ppm (1e-6 s/s, which keeps the system
  well conditioned: in s/s its process sigma is ~1e-8 next to pose sigmas of ~1e-2). The simulator's and real NTP clocks
  stamp with white jitter: ``O(k) = B(k) + e_k``, ``e_k ~ N(0, jitter^2)``, so the frame offset is tied
  to the bias by a jitter factor and the bias follows an integrated random walk
  ``B(k) = B(k-1) + D(k-1) dt + w_b``, ``D(k) = D(k-1) + w_d`` (the same model as the Kalman filter of
  :mod:`lidar_fg.estimation.clock`). Without drift (``estimate_drift=False``) ``B`` is a plain random walk.

Factors (the custom ones have analytic Jacobians, checked numerically in tests/test_estimation_factors.py):

* map registration: ``PriorFactorPose3`` on ``X(k)`` with the registration information;
* odometry: ``BetweenFactorPose3(X(k-1), X(k))``; without odometry a loose motion prior takes its place;
* clock: the process factor above (custom, 2-D, exact discrete covariance) and the jitter factor;
  across a detected NTP step the bias process noise is inflated by ``step_sigma``;
* time match: ``PriorFactorDouble`` on ``O(k)`` with a Huber or Cauchy kernel (a wrong match is an outlier); for a
  target moving at least ``COUPLING_MIN_SPEED`` by its GNSS (``time_match_on_pose``) a custom factor on ``O(k),
  X(k)`` [, ``S(j)``]: the peak moves with the estimated position by the match's pose gradient, and the matches of a
  segment share a systematic error ``S(j)`` (uncoupled matches with a pose gradient share it too, a custom factor on
  ``O(k), S(j)``);
* registration bias (a target with GNSS, ``map_bias_from_registration`` or ``map_bias_sigma`` > 0): the map
  registrations of a segment (``map_bias_segment_m`` along the GNSS track) measure ``M(j)^-1 X(k)``, ``M(j)`` a
  translation shared by the segment's frames with a zero-mean prior: by default the mean position covariance of the
  middle half of the segment's registrations (together they are no better than one of them);
* GNSS pose-time coupling (custom, ``X(k), O(k)``): ``p + R lever - g(s_k + O)``, with ``g`` the GNSS
  track interpolated at the candidate time and its segment velocity the derivative w.r.t. ``O``;
* rig observation (custom, ``X(k), O(k)`` [, ``L(0)``]): the reference sees the rig centroid ``c`` at its
  time ``t_c``; horizontally ``c ~ p + R b + v (t_c - s_k - O)``, ``v`` the sensor velocity (from the GNSS
  track at ``t_c``, else from neighbouring frame estimates, frozen when the factor is built). ``b`` is the
  constant body offset of the centroid in the sensor frame: either a configured constant whose
  uncertainty ``rig_offset_sigma`` is added to the factor's sigma, or (``estimate_rig_offset``) the
  variable ``L(0)`` with a prior, estimated jointly;
* AHRS: ``PoseRotationPrior3D`` on ``X(k)`` whose covariance is the roll/pitch/yaw covariance mapped into
  the body-frame rotation tangent (:func:`rpy_to_body_jacobian`);
* initial priors: bias and drift at the first frame, a (loose) pose prior.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, D, L, M, O, S, X

from lidar_fg.config import Config
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.geometry import T_from_rpy
from lidar_fg.guarantee.position import position_covariance

__all__ = ["B", "D", "L", "M", "O", "S", "X", "FactorBuilder", "FactorConfig", "FrameFactors", "rpy_to_body_jacobian"]

KERNELS = ("none", "huber", "cauchy")
MAP_BIAS_RECENT = 10  # online: the registrations whose covariances make a new segment's M(j) prior
MAP_BIAS_MAX_VAR = 100.0  # m^2: a registration's null direction enters M(j)'s prior as 10 m, not as infinity
COUPLING_MIN_SPEED = 0.2  # m/s: a slower target's pose hardly depends on its clock (time matches stay priors)
PPM = 1e-6  # unit of the drift variables D(k)


@dataclass
class FactorConfig(Config):
    """Noise and robustness parameters of the factors (defaults: the simulator's sensors, docs/simulator.md)."""

    estimate_drift: bool = True
    clock_bias_rw: float = 1e-4  # s/sqrt(s): random walk of the clock bias (without drift, raise it)
    clock_drift_rw: float = 1e-7  # (s/s)/sqrt(s): random walk of the drift
    jitter_sigma: float = 2e-3  # s: white stamping jitter, O(k) - B(k)
    step_sigma: float = 0.1  # s: bias change allowed across a detected NTP step
    prior_offset_sigma: float = 0.5  # s: first-frame bias prior (offsets are within +/- 0.5 s)
    prior_drift_sigma: float = 5e-5  # s/s: first-frame drift prior (+/- 50 ppm)
    time_match_kernel: str = "huber"
    time_match_kernel_k: float = 1.345  # in sigmas
    gnss_sigma_vertical_ratio: float = 2.0  # vertical sigma = ratio * the series' (horizontal) sigma
    gnss_sigma_inflation: float = 2.1  # multiplies the GNSS sigmas (time-correlated errors). Fitted (seeds:
    # bench/seeds.py FITTED) on the simulator, rooftop seed 1, 40 frames (scripts/calibrate_sync.py, docs/sync.md):
    # fixes vs truth have z rms ~1.0 (horizontal; vertical 1.2 at the 2x ratio) but an integrated autocorrelation time
    # of 4.3 frames (Gauss-Markov, 2 s), so sqrt(4.3) x 1.0 = 2.1. Offline fg there: offset NEES 0.27 -> 0.41, pose NEES
    # 5.6 -> 5.4; rooftop seed 3 (GNSS the only clock evidence) offset NEES 13.9 -> 7.7.
    gnss_kernel: str = "huber"
    gnss_kernel_k: float = 3.0
    gnss_max_gap: float = 0.5  # s: no GNSS factor across a longer gap between fixes
    rig_offset_sensor: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rig centroid in the sensor frame (m)
    # the body offset is estimated (L(0)) with a 1 m prior, offline and online (the fixed-lag window keeps L(0)): a
    # hand-held sensor is ~0.4 m in front of its carrier's body, a roof sensor a metre or more from a car's centre. A
    # 0.1 m constant treated as independent noise per sighting averaged into a small, wrong sigma: rooftop development
    # seed 204 offline 22 ms off with a 7.9 ms sigma (estimated: 7 ms, sigma 8 ms), online 33.9 -> 16.7 ms; synthetic
    # rig-only walks with the centroid 0.4 m behind the sensor, online 14-16 ms / NEES 6-8 -> 2.1-3.1 ms / NEES 0.15-0.3
    rig_offset_sigma: float = 1.0  # m: its uncertainty: the prior of L(0), or (not estimated) added to each sighting
    estimate_rig_offset: bool = True  # estimate it as L(0)
    rig_kernel: str = "huber"
    rig_kernel_k: float = 2.0
    ahrs_sigma_roll_pitch_deg: float | None = 0.3  # None: the series' sigma
    ahrs_sigma_yaw_deg: float | None = None  # None: the series' sigma
    ahrs_use_yaw: bool = True
    ahrs_max_gap: float = 0.2  # s
    motion_sigma_trans: float = 1.0  # m/sqrt(s): loose motion prior used when a frame has no odometry
    motion_sigma_rot_deg: float = 20.0  # deg/sqrt(s)
    initial_pose_sigma_trans: float = 100.0  # m: pose prior on the first frame (the initial alignment)
    initial_pose_sigma_rot_deg: float = 90.0
    time_match_on_pose: bool = True  # for a target moving by its GNSS, the time match as a factor on O(k) and X(k): its
    # peak moves with the pose by the match's pose gradient (TimeSimilarity.pose_gradient); docs/similarity.md
    time_match_systematic_m: float = 0.02  # m: > 0 (with time_match_on_pose): the matches of a segment share a
    # systematic error S(j) (s), prior sigma this many metres of actor surface (seen from behind by one scanner, from
    # the front by the other) times |J| of the match that opens the segment
    map_bias_from_registration: bool = True  # a navigated target's registrations share a systematic position error
    # M(j) per segment, its prior the mean covariance of the middle half of the segment's registrations (online: last
    # MAP_BIAS_RECENT when the segment opens): a segment's registrations together are no better than one of them. Its
    # errors come from the structure in view (one deck, one facade), the same for every frame, not independent: with
    # them independent the map's clock evidence averaged over a segment into a small, wrong sigma (rooftop
    # development seeds 11 / 13, offline 40 frames: 37.8 / 424 ms off with sigmas of 7 / 47 ms; docs/similarity.md)
    map_correlation_frames: float = 5.3  # frames: the map registrations' integrated autocorrelation time, the part of
    # SyncConfig.map_inflation (4900 = 929 NEES per dof x 5.3 frames, rooftop seed 1) that stands for their correlation
    # over frames, not for one frame's error: a single registration's covariance is the graph's x 1 / 5.3
    # (match_position_covariance)
    map_bias_sigma: float = 0.0  # m: without map_bias_from_registration, > 0: M(j) with this prior sigma per axis
    map_bias_segment_m: float = 10.0  # m along the GNSS track: the segment of M(j) (the structure in view changes)
    map_bias_segment_s: float = 10.0  # s: the segment of the matches' shared error S(j)

    choices = {"time_match_kernel": KERNELS, "gnss_kernel": KERNELS, "rig_kernel": KERNELS}


def _robust(kind: str, k: float, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    if kind == "none":
        return base
    m = gtsam.noiseModel.mEstimator
    est = m.Huber.Create(k) if kind == "huber" else m.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def information_model(information: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from a 6x6 (or n x n) information matrix (symmetrised)."""
    info = np.asarray(information, dtype=np.float64)
    return gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T))


def rpy_to_body_jacobian(rpy: np.ndarray) -> np.ndarray:
    """J with ``delta_theta_body = J @ delta_rpy`` for R = Rz(yaw) Ry(pitch) Rx(roll) (right perturbation)."""
    r, p, _ = rpy
    sr, cr, sp, cp = np.sin(r), np.cos(r), np.sin(p), np.cos(p)
    return np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])


def clock_process_covariance(dt: float, q_bias: float, q_drift: float) -> np.ndarray:
    """Discrete covariance of [bias, drift] over ``dt`` for the integrated random walk (q = rw^2)."""
    return np.array(
        [[q_bias * dt + q_drift * dt**3 / 3.0, q_drift * dt**2 / 2.0], [q_drift * dt**2 / 2.0, q_drift * dt]]
    )


# --- custom factor error functions (closures over constant data) -------------------------------------------


def clock_process_error(dt: float):
    """r = [B_k - B_{k-1} - D_{k-1} dt, D_k - D_{k-1}] over keys (B_{k-1}, D_{k-1}, B_k, D_k), D in ppm."""
    a = dt * PPM
    J = [np.array([[-1.0], [0.0]]), np.array([[-a], [-1.0]]), np.array([[1.0], [0.0]]), np.array([[0.0], [1.0]])]

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        k = this.keys()
        b0, d0, b1, d1 = v.atDouble(k[0]), v.atDouble(k[1]), v.atDouble(k[2]), v.atDouble(k[3])
        if H is not None:
            for i in range(4):
                H[i] = J[i]
        return np.array([b1 - b0 - d0 * a, d1 - d0])

    return error


def time_match_error(peak: float, gradient: np.ndarray, position: np.ndarray):
    """r = O - peak - J (p - p0) [- S] over keys (O(k), X(k) [, S(j)]): the match made with the sensor at ``p0``
    peaks ``J (p - p0)`` later when the sensor was at ``p`` (``J`` the pose gradient, s/m, map frame); ``S(j)`` (s) a
    systematic error the segment's matches share."""
    J, p0 = np.asarray(gradient, float), np.asarray(position, float)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        k = this.keys()
        pose = v.atPose3(k[1])
        sys_s = v.atDouble(k[2]) if len(k) > 2 else 0.0
        if H is not None:
            H[0] = np.ones((1, 1))
            H[1] = np.hstack([np.zeros(3), -J @ pose.rotation().matrix()]).reshape(1, 6)
            if len(k) > 2:
                H[2] = -np.ones((1, 1))
        return np.array([v.atDouble(k[0]) - peak - J @ (pose.translation() - p0) - sys_s])

    return error


def time_match_shared_error(peak: float):
    """r = O - peak - S over keys (O(k), S(j)): a match whose peak does not move with the pose (a fixed or slow
    target) with the systematic error ``S(j)`` (s) its segment's matches share."""
    J = [np.ones((1, 1)), -np.ones((1, 1))]

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        k = this.keys()
        if H is not None:
            H[0], H[1] = J[0], J[1]
        return np.array([v.atDouble(k[0]) - peak - v.atDouble(k[1])])

    return error


def gnss_error(stamp: float, nav: Navigation):
    """r = p + R lever - g(stamp + O) over keys (X(k), O(k)), 3-D, map frame."""
    track, lever = nav.track, nav.lever_arm_sensor
    lever_skew = _skew(lever)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        k = this.keys()
        pose = v.atPose3(k[0])
        t = stamp + v.atDouble(k[1])
        R = pose.rotation().matrix()
        if H is not None:
            H[0] = np.hstack([-R @ lever_skew, R])
            H[1] = -track.velocity(t).reshape(3, 1)
        return pose.translation() + R @ lever - track.position(t)

    return error


def rig_error(stamp: float, t_c: float, centroid: np.ndarray, velocity: np.ndarray, offset_sensor: np.ndarray | None):
    """Horizontal r = (p + R b + v (t_c - stamp - O) - c)[:2] over keys (X(k), O(k)[, L(0)]).

    ``offset_sensor`` is the constant body offset b; None means b is the third key (Point3 ``L(0)``).
    """
    c = np.asarray(centroid, dtype=np.float64).reshape(3)
    vel = np.asarray(velocity, dtype=np.float64).reshape(3)
    JO = -vel[:2].reshape(2, 1)
    b_const = None if offset_sensor is None else np.asarray(offset_sensor, dtype=np.float64).reshape(3)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        k = this.keys()
        pose = v.atPose3(k[0])
        O_k = v.atDouble(k[1])
        b = b_const if b_const is not None else v.atPoint3(k[2])
        R = pose.rotation().matrix()
        if H is not None:
            H[0] = np.hstack([-R @ _skew(b), R])[:2]
            H[1] = JO
            if b_const is None:
                H[2] = R[:2].copy()
        return (pose.translation() + R @ b + vel * (t_c - stamp - O_k) - c)[:2]

    return error


def across_track_residual(m: FrameMeasurements, nav: Navigation, cfg: FactorConfig,
                          offset_guess: float) -> tuple[float, float] | None:
    """(r, var): frame ``m``'s registered sensor position less GNSS at ``stamp + offset_guess``, across the horizontal
    velocity (m), and the GNSS factor's variance there; None without a registration, GNSS there or
    ``COUPLING_MIN_SPEED``. The clock moves a GNSS position along the track only, so across it the residual is the
    registration's own error (and GNSS noise): a measured scale of the registration errors
    (``coupling.single_frame_offset_sigma``)."""
    track = nav.track
    t = m.stamp + offset_guess
    if not m.has_map or track is None or not np.isfinite(t) or not track.covers(t, cfg.gnss_max_gap):
        return None
    v = track.velocity(t)
    speed = float(np.hypot(v[0], v[1]))
    if speed < COUPLING_MIN_SPEED:
        return None
    n = np.array([-v[1], v[0], 0.0]) / speed
    R = m.T_map_sensor[:3, :3]
    r = float((m.T_map_sensor[:3, 3] + R @ nav.lever_arm_sensor - track.position(t)) @ n)
    return r, float((track.sigma_at(t) * cfg.gnss_sigma_inflation) ** 2)


@dataclass
class FrameFactors:
    """The factors and initial values for one target frame, with what went into them."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    used: dict  # flags: map, odometry, motion_prior, time_match, gnss, rig (count), ahrs, step


class FactorBuilder:
    """Builds the factors of one frame; the smoother and the online synchroniser both call :meth:`frame`."""

    def __init__(self, cfg: FactorConfig | None = None, nav: Navigation | None = None):
        self.cfg = cfg or FactorConfig()
        self.nav = nav or Navigation()
        c = self.cfg
        # noise models built once and named
        self.jitter_noise = gtsam.noiseModel.Isotropic.Sigma(1, c.jitter_sigma)
        self.prior_bias_noise = gtsam.noiseModel.Isotropic.Sigma(1, c.prior_offset_sigma)
        self.prior_drift_noise = gtsam.noiseModel.Isotropic.Sigma(1, c.prior_drift_sigma / PPM)
        self.initial_pose_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, np.radians(c.initial_pose_sigma_rot_deg)), np.full(3, c.initial_pose_sigma_trans)]
        )
        self.rig_offset_noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(3, max(c.rig_offset_sigma, 1e-3)))
        self.rig_offset_sensor = np.asarray(c.rig_offset_sensor, dtype=np.float64)

    # --- single factors -----------------------------------------------------------------------------------

    def map_prior(self, k: int, T_map_sensor: np.ndarray, information: np.ndarray,
                  bias_key: int | None = None) -> gtsam.NonlinearFactor:
        """The registration as a prior on ``X(k)``; with ``bias_key`` (a Pose3 ``M(j)``, translation only) the
        registration measures ``M(j)^-1 X(k)``: the pose less a systematic error shared by the segment's frames."""
        if bias_key is None:
            return gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_map_sensor), information_model(information))
        return gtsam.BetweenFactorPose3(bias_key, X(k), gtsam.Pose3(T_map_sensor), information_model(information))

    @property
    def models_map_bias(self) -> bool:
        """Whether the registrations carry a shared bias ``M(j)`` (a target with GNSS: its clock moves its pose)."""
        c = self.cfg
        return self.nav.track is not None and (c.map_bias_from_registration or c.map_bias_sigma > 0)

    def across_track_residual(self, m: FrameMeasurements, offset_guess: float) -> tuple[float, float] | None:
        """:func:`across_track_residual` with this builder's navigation and configuration."""
        return across_track_residual(m, self.nav, self.cfg, offset_guess)

    def map_bias_prior(self, key: int, position_covariances: Sequence[np.ndarray] = ()) -> gtsam.NonlinearFactor:
        """Zero-mean prior of a segment's registration bias ``M(j)`` (rotation held at identity): with
        ``map_bias_from_registration`` the mean covariance of the middle half (by trace) of ``position_covariances``
        (3x3, map frame: the segment's registrations), else ``map_bias_sigma`` per axis. A mean of covariances lies,
        along every direction, between its members' (the along-track one sets the clock's sigma), which an
        element-wise median need not (it mixes the axes of differently oriented ones); the trimming keeps a degenerate
        registration out. Measured on rooftop development seed 18 both give 0.50 m along the track (its registrations
        0.29-0.72 m): the choice is for the guarantee, not from a measured difference. (Widening it by the
        registrations' residual to GNSS across the track, :func:`across_track_residual`, was tried: the estimates moved
        and evaluation seeds rooftop 1004 online / randomised 1004 offline went 43.6 / 106.8 -> 116.3 / 218.0 ms; only
        the frames' floor uses it.)"""
        cov = np.eye(6) * 1e-12
        if self.cfg.map_bias_from_registration:
            if not len(position_covariances):
                raise ValueError("map_bias_prior: no registration covariance for the segment's bias")
            covs = np.asarray(position_covariances, float)
            w, V = np.linalg.eigh(0.5 * (covs + covs.transpose(0, 2, 1)))
            covs = (V * np.clip(w, 1e-8, MAP_BIAS_MAX_VAR)[:, None, :]) @ V.transpose(0, 2, 1)  # a null direction:
            # wide, not infinite
            order = np.argsort(np.trace(covs, axis1=1, axis2=2))
            n = len(order)
            cov[3:, 3:] = covs[order[n // 4: max(n - n // 4, n // 4 + 1)]].mean(axis=0)
        else:
            cov[3:, 3:] = np.eye(3) * self.cfg.map_bias_sigma**2
        return gtsam.PriorFactorPose3(key, gtsam.Pose3(), gtsam.noiseModel.Gaussian.Covariance(cov))

    def map_bias_key(self, stamp: float) -> int | None:
        """``M(j)`` for a frame at ``stamp``, segments of ``map_bias_segment_m`` along the GNSS track (at the raw
        stamp: only the segment boundaries depend on it), or None when the bias is not modelled
        (:attr:`models_map_bias`)."""
        if not self.models_map_bias:
            return None
        return M(int(max(self.nav.track.arc_length(stamp), 0.0) // max(self.cfg.map_bias_segment_m, 1e-3)))

    def odometry(self, k: int, T_prev_curr: np.ndarray, information: np.ndarray) -> gtsam.NonlinearFactor:
        return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(T_prev_curr), information_model(information))

    def motion_prior(self, k: int, T_prev_curr_guess: np.ndarray, dt: float) -> gtsam.NonlinearFactor:
        """Loose stand-in for missing odometry (keeps every pose constrained, sigma growing with dt)."""
        c, sdt = self.cfg, np.sqrt(max(dt, 1e-3))
        sig = np.r_[np.full(3, np.radians(c.motion_sigma_rot_deg) * sdt), np.full(3, c.motion_sigma_trans * sdt)]
        return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(T_prev_curr_guess),
                                        gtsam.noiseModel.Diagonal.Sigmas(sig))

    def initial_pose_prior(self, k: int, T_map_sensor: np.ndarray) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_map_sensor), self.initial_pose_noise)

    def clock_priors(self, k: int, bias: float, drift: float = 0.0) -> list[gtsam.NonlinearFactor]:
        out = [gtsam.PriorFactorDouble(B(k), bias, self.prior_bias_noise)]
        if self.cfg.estimate_drift:
            out.append(gtsam.PriorFactorDouble(D(k), drift / PPM, self.prior_drift_noise))
        return out

    def clock_process(self, k: int, dt: float, step: bool = False) -> gtsam.NonlinearFactor:
        """Bias (and drift) process between frames k-1 and k; ``step``: an NTP step happened in between."""
        c = self.cfg
        q_b = c.clock_bias_rw**2 + (c.step_sigma**2 / max(dt, 1e-6) if step else 0.0)
        if not c.estimate_drift:
            noise = gtsam.noiseModel.Isotropic.Sigma(1, np.sqrt(q_b * dt))
            return gtsam.BetweenFactorDouble(B(k - 1), B(k), 0.0, noise)
        S = np.diag([1.0, 1.0 / PPM])
        cov = S @ clock_process_covariance(dt, q_b, c.clock_drift_rw**2) @ S
        return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov), [B(k - 1), D(k - 1), B(k), D(k)],
                                  clock_process_error(dt))

    def jitter(self, k: int) -> gtsam.NonlinearFactor:
        return gtsam.BetweenFactorDouble(B(k), O(k), 0.0, self.jitter_noise)

    def time_match(self, k: int, peak: float, sigma: float, gradient: np.ndarray | None = None,
                   position: np.ndarray | None = None, systematic_key: int | None = None) -> gtsam.NonlinearFactor:
        """The match as a prior on ``O(k)``; with its pose ``gradient`` (s/m) and the ``position`` it was made at
        (the caller decides, :meth:`coupled_match`), a factor on ``O(k), X(k)`` [, ``S(j)``] whose peak moves with the
        estimated position (:func:`time_match_error`)."""
        c = self.cfg
        noise = _robust(c.time_match_kernel, c.time_match_kernel_k, gtsam.noiseModel.Isotropic.Sigma(1, sigma))
        if gradient is None or position is None:
            if systematic_key is not None:
                return gtsam.CustomFactor(noise, [O(k), systematic_key], time_match_shared_error(float(peak)))
            return gtsam.PriorFactorDouble(O(k), float(peak), noise)
        keys = [O(k), X(k)] + ([systematic_key] if systematic_key is not None else [])
        return gtsam.CustomFactor(noise, keys, time_match_error(peak, gradient, position))

    def couples_time_to_pose(self, t: float) -> bool:
        """Whether a time match at (reference) time ``t`` is a factor on the pose too (``time_match_on_pose``): for a
        target moving at least ``COUPLING_MIN_SPEED`` by its GNSS then, whose clock moves its pose; a fixed or
        stopped target's pose does not depend on its clock (playground evaluation seeds 1002 / 1004 offline: 3.1 /
        1.8 ms as priors, 7.8 / 4.0 ms coupled)."""
        track = self.nav.track
        if not self.cfg.time_match_on_pose or track is None or not np.isfinite(t) or not track.covers(t):
            return False
        return float(np.linalg.norm(track.velocity(t)[:2])) >= COUPLING_MIN_SPEED

    def segment(self, stamp: float, stamp0: float) -> int:
        return int(max(stamp - stamp0, 0.0) // max(self.cfg.map_bias_segment_s, 1e-3))

    def coupled_match(self, m: FrameMeasurements, offset_guess: float) -> bool:
        """Frame ``m``'s time match is a factor on its pose: it has a pose gradient and the target moves
        (:meth:`couples_time_to_pose` at ``m.stamp + offset_guess``)."""
        return (m.has_time_match and m.offset_pose_gradient is not None and m.offset_position is not None
                and self.couples_time_to_pose(m.stamp + offset_guess))

    def shares_systematic(self, m: FrameMeasurements) -> bool:
        """Frame ``m``'s time match carries its segment's shared error ``S(j)``: it has a pose gradient (the prior's
        scale), coupled to the pose or not. Two scanners see an actor's surfaces from different sides whether the
        target moves or stands: uncoupled, the matches of a fixed target averaged that shared error away (playground
        development seed 6, 40 frames: 29 ms off with a 4.3 ms sigma)."""
        return m.has_time_match and m.offset_pose_gradient is not None

    def match_offset(self, m: FrameMeasurements, position: np.ndarray, offset_guess: float) -> float:
        """The offset frame ``m``'s time match says with the sensor at ``position`` (map frame): its peak, moved by
        its pose gradient when it is coupled (:meth:`coupled_match`, :func:`time_match_error`)."""
        if not self.coupled_match(m, offset_guess):
            return float(m.offset_peak)
        return float(m.offset_peak + m.offset_pose_gradient @ (np.asarray(position, float) - m.offset_position))

    def systematic_key(self, stamp: float, stamp0: float) -> int | None:
        """``S(j)`` for a coupled time match at ``stamp`` (segments of ``map_bias_segment_s``), None when not
        modelled (``time_match_systematic_m`` 0)."""
        if self.cfg.time_match_systematic_m <= 0 or not self.cfg.time_match_on_pose:
            return None
        return S(self.segment(stamp, stamp0))

    def systematic_prior(self, key: int, gradient: np.ndarray, sigma: float | None = None,
                         position_covariance: np.ndarray | None = None) -> gtsam.NonlinearFactor:
        """Zero-mean prior of ``S(j)``: ``time_match_systematic_m`` of surface times ``|J|`` (s/m) of the match that
        opens the segment, or ``sigma`` (s) when larger (the smoother's estimate from the data). A match that does not
        move with the pose (not coupled) was made at its frame's registered position, whose error the segment's
        matches share too (a fixed target's registrations see the same structure): ``position_covariance`` (3x3, map
        frame) adds ``J' C J`` in quadrature (playground development seed 10, 40 frames: registered 20-30 cm off,
        every match ~J.dp = 60-80 ms late; 134 ms off with a 9 ms sigma)."""
        base = self.cfg.time_match_systematic_m * float(np.linalg.norm(gradient))
        if position_covariance is not None:
            base = float(np.hypot(base, np.sqrt(max(gradient @ position_covariance @ gradient, 0.0))))
        base = max(base, 1e-6)
        return gtsam.PriorFactorDouble(key, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, max(base, sigma or 0.0)))

    def match_position_covariance(self, m: FrameMeasurements, offset_guess: float) -> np.ndarray | None:
        """The registered position covariance (3x3, map) an uncoupled match of frame ``m`` was made at, for
        :meth:`systematic_prior` (one registration's: the graph's ``map_information`` x ``map_correlation_frames``
        as information); None when the match is coupled (the graph moves it with the pose) or the frame has
        no registration."""
        if self.coupled_match(m, offset_guess) or not m.has_map:
            return None
        single = m.map_information * max(self.cfg.map_correlation_frames, 1.0)  # one frame's error, not a share
        return position_covariance(single, m.T_map_sensor[:3, :3])

    def gnss(self, k: int, stamp: float, offset_guess: float) -> gtsam.NonlinearFactor | None:
        """GNSS pose-time factor, or None when the GNSS track does not cover ``stamp + offset_guess``."""
        nav, c = self.nav, self.cfg
        if nav.track is None:
            return None
        t = stamp + offset_guess
        if not nav.track.covers(t, c.gnss_max_gap):
            return None
        s = nav.track.sigma_at(t) * c.gnss_sigma_inflation
        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([s, s, s * c.gnss_sigma_vertical_ratio]))
        return gtsam.CustomFactor(_robust(c.gnss_kernel, c.gnss_kernel_k, base), [X(k), O(k)], gnss_error(stamp, nav))

    def rig(self, k: int, stamp: float, t_c: float, centroid: np.ndarray, sigma: float,
            velocity: np.ndarray) -> gtsam.NonlinearFactor:
        c = self.cfg
        if c.estimate_rig_offset:
            keys, b, s = [X(k), O(k), L(0)], None, sigma
        else:
            keys, b, s = [X(k), O(k)], self.rig_offset_sensor, float(np.hypot(sigma, c.rig_offset_sigma))
        noise = _robust(c.rig_kernel, c.rig_kernel_k, gtsam.noiseModel.Isotropic.Sigma(2, s))
        return gtsam.CustomFactor(noise, keys, rig_error(stamp, t_c, centroid, velocity, b))

    def rig_offset_prior(self) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorPoint3(L(0), self.rig_offset_sensor, self.rig_offset_noise)

    def ahrs(self, k: int, stamp: float) -> gtsam.NonlinearFactor | None:
        """Attitude prior from the AHRS sample interpolated at the (target-clock) stamp, or None."""
        c = self.cfg
        got = self.nav.ahrs_at(stamp, c.ahrs_max_gap)
        if got is None:
            return None
        rpy, sigma = got
        s_rp = np.radians(c.ahrs_sigma_roll_pitch_deg) if c.ahrs_sigma_roll_pitch_deg is not None else sigma
        s_y = np.radians(c.ahrs_sigma_yaw_deg) if c.ahrs_sigma_yaw_deg is not None else sigma
        if not c.ahrs_use_yaw:
            s_y = np.pi
        J = rpy_to_body_jacobian(rpy)
        cov = J @ np.diag([s_rp**2, s_rp**2, s_y**2]) @ J.T
        R = gtsam.Rot3(T_from_rpy(*rpy)[:3, :3])
        return gtsam.PoseRotationPrior3D(X(k), R, gtsam.noiseModel.Gaussian.Covariance(cov))

    # --- one frame ----------------------------------------------------------------------------------------

    def frame(
        self,
        m: FrameMeasurements,
        *,
        first: bool,
        dt: float,
        offset_guess: float,
        drift_guess: float,
        T_guess: np.ndarray,
        T_prev_curr_guess: np.ndarray | None,
        accept_match: bool,
        step: bool = False,
        rig_velocity: callable | None = None,
        initial_pose: np.ndarray | None = None,
        restart_priors: tuple[float, float, np.ndarray] | None = None,
        map_bias_key: int | None = None,
        systematic_key: int | None = None,
    ) -> FrameFactors:
        """Factors and initial values of frame ``m.frame``.

        ``first``: no previous frame in the graph (priors instead of process factors); ``dt``: stamp
        difference to the previous frame; ``offset_guess``/``drift_guess``/``T_guess``: linearisation
        point; ``T_prev_curr_guess``: motion used by the loose motion prior when there is no odometry;
        ``accept_match``: the clock gate's verdict on the time match; ``step``: an NTP step was detected
        before this frame; ``rig_velocity(t_c)``: sensor velocity (map frame) for rig observations;
        ``initial_pose``: the initial alignment for the first frame's pose prior (else ``T_guess``);
        ``restart_priors``: (bias sigma, drift sigma, 6x6 pose covariance) replacing the first-frame priors
        when the online estimator re-roots its graph at this frame; ``map_bias_key``: the segment's registration
        bias ``M(j)`` (:meth:`map_bias_key`), ``systematic_key``: the segment's shared match error ``S(j)``
        (:meth:`systematic_key`; used when the match is coupled, :meth:`coupled_match`); their values and priors are
        the caller's.
        """
        k, g, vals = m.frame, gtsam.NonlinearFactorGraph(), gtsam.Values()
        used = {"map": False, "odometry": False, "motion_prior": False, "time_match": False, "gnss": False,
                "rig": 0, "ahrs": False, "step": bool(step)}
        vals.insert(X(k), gtsam.Pose3(T_guess))
        vals.insert(O(k), float(offset_guess))
        vals.insert(B(k), float(offset_guess))
        if self.cfg.estimate_drift:
            vals.insert(D(k), float(drift_guess) / PPM)
        if first and restart_priors is not None:
            s_b, s_d, pose_cov = restart_priors
            g.add(gtsam.PriorFactorDouble(B(k), offset_guess, gtsam.noiseModel.Isotropic.Sigma(1, s_b)))
            if self.cfg.estimate_drift:
                g.add(gtsam.PriorFactorDouble(D(k), drift_guess / PPM, gtsam.noiseModel.Isotropic.Sigma(1, s_d / PPM)))
            g.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_guess), gtsam.noiseModel.Gaussian.Covariance(pose_cov)))
        elif first:
            for f in self.clock_priors(k, offset_guess, drift_guess):
                g.add(f)
            g.add(self.initial_pose_prior(k, T_guess if initial_pose is None else initial_pose))
        else:
            g.add(self.clock_process(k, dt, step))
            if m.has_odometry:
                g.add(self.odometry(k, m.T_prev_curr, m.odom_information))
                used["odometry"] = True
            else:
                g.add(self.motion_prior(k, np.eye(4) if T_prev_curr_guess is None else T_prev_curr_guess, dt))
                used["motion_prior"] = True
        g.add(self.jitter(k))
        if m.has_map:
            g.add(self.map_prior(k, m.T_map_sensor, m.map_information, map_bias_key))
            used["map"] = True
        if m.has_time_match and accept_match:
            coupled = self.coupled_match(m, offset_guess)
            g.add(self.time_match(k, m.offset_peak, m.offset_sigma, m.offset_pose_gradient if coupled else None,
                                  m.offset_position, systematic_key if self.shares_systematic(m) else None))
            used["time_match"] = True
        f = self.gnss(k, m.stamp, offset_guess)
        if f is not None:
            g.add(f)
            used["gnss"] = True
        for t_c, xyz, sigma in m.rig_observations:
            vel = np.zeros(3) if rig_velocity is None else rig_velocity(t_c)
            g.add(self.rig(k, m.stamp, t_c, xyz, sigma, vel))
            used["rig"] += 1
        f = self.ahrs(k, m.stamp)
        if f is not None:
            g.add(f)
            used["ahrs"] = True
        return FrameFactors(g, vals, used)


def pose_guess(m: FrameMeasurements, nav: Navigation, offset_guess: float, T_prev: np.ndarray | None,
               motion_prev: np.ndarray | None) -> np.ndarray:
    """Linearisation point of ``X(k)``: map registration, else odometry from the previous estimate, else
    GNSS position (with AHRS or previous rotation), else constant-velocity extrapolation, else identity."""
    if m.has_map:
        return np.asarray(m.T_map_sensor, dtype=np.float64)
    if T_prev is not None and m.has_odometry:
        return T_prev @ m.T_prev_curr
    T = np.eye(4) if T_prev is None else T_prev @ (np.eye(4) if motion_prev is None else motion_prev)
    att = nav.ahrs_at(m.stamp)
    if att is not None:
        T = T.copy()
        T[:3, :3] = T_from_rpy(*att[0])[:3, :3]
    t = m.stamp + offset_guess
    if nav.track is not None and nav.track.covers(t):
        T = T.copy()
        T[:3, 3] = nav.track.position(t) - T[:3, :3] @ nav.lever_arm_sensor
    return T
