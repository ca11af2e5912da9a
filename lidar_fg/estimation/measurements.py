"""What the estimator consumes: one :class:`FrameMeasurements` per target frame plus :class:`Navigation`.

Frames and conventions (``docs/design.md`` section 4):

* map frame = world shifted by a fixed origin (m); every pose is ``T_map_sensor`` (4x4).
* ``stamp`` is the frame's stamp on the *target* clock (s); the true (reference / GNSS) time of the
  same instant is ``t = stamp + offset``.
* information matrices are 6x6 in GTSAM's Pose3 tangent order ``[rot (rad), trans (m)]`` for the right
  perturbation ``T exp(xi)`` (what :class:`lidar_fg.registration.RegistrationResult` gives).

The similarity stage fills :class:`FrameMeasurements`; every field except ``frame`` and ``stamp`` is
optional, and a frame with nothing but its stamp is valid (an outage): the estimator still returns a row.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lidar_fg.types import AhrsSeries, GnssSeries


@dataclass
class FrameMeasurements:
    """Everything measured for target frame ``frame``.

    Attributes:
        frame: 0-based target frame index (stamp order).
        stamp: stamp on the target clock, s.
        T_map_sensor, map_information: G-ICP of the frame against the reference base map (pose and 6x6
            information, [rot, trans]).
        T_prev_curr, odom_information: G-ICP of this frame against frame ``frame - 1``
            (``T_prev_curr = T_map_prev^-1 T_map_curr``) and its 6x6 information.
        offset_peak, offset_sigma: the time match, the peak of the similarity likelihood over the clock
            offset (s, ``t = stamp + offset``) and its standard deviation (s).
        offset_informative: False when the likelihood was flat / ambiguous (the peak is then ignored).
        offset_on_edge: the likelihood's best offset lay on the edge of its search window (the clock may be
            outside it: the tracker widens the next window).
        offset_pose_gradient, offset_position: how the peak moves per metre the frame moves (s/m, map frame) and the
            sensor position the match was made at; with them the time match is a factor on the pose as well.
        rig_observations: the reference saw the target rig as a moving cluster: tuples of
            (reference time t_c (s), cluster centroid xyz in the map frame (m), horizontal sigma (m)).
        problem: why the frame's points could not be used (empty, invalid, no registration), or "".
    """

    frame: int
    stamp: float
    T_map_sensor: np.ndarray | None = None
    map_information: np.ndarray | None = None
    T_prev_curr: np.ndarray | None = None
    odom_information: np.ndarray | None = None
    offset_peak: float | None = None
    offset_sigma: float | None = None
    offset_informative: bool = False
    offset_on_edge: bool = False
    offset_pose_gradient: np.ndarray | None = None
    offset_position: np.ndarray | None = None
    rig_observations: list[tuple[float, np.ndarray, float]] = field(default_factory=list)
    problem: str = ""  # why the frame's own data could not be used ("" when it could)

    @property
    def has_map(self) -> bool:
        return self.T_map_sensor is not None and self.map_information is not None

    @property
    def has_odometry(self) -> bool:
        return self.T_prev_curr is not None and self.odom_information is not None

    @property
    def has_time_match(self) -> bool:
        return (
            self.offset_informative
            and self.offset_peak is not None
            and self.offset_sigma is not None
            and np.isfinite(self.offset_peak)
            and np.isfinite(self.offset_sigma)
            and self.offset_sigma > 0
        )


class GnssTrack:
    """A :class:`GnssSeries` in the map frame seen as a piecewise-linear track on GNSS (= reference) time.

    ``position(t)`` interpolates linearly; ``velocity(t)`` is the slope of the same segment, so it is the
    exact derivative of ``position`` away from the knots (the pose-time factor's Jacobian relies on it).
    Outside the series both extrapolate the end segment; :meth:`covers` says whether ``t`` is inside.

    ``smooth_s`` > 0 first smooths the fixes with a Savitzky-Golay filter (quadratic, that many seconds,
    within runs of regular sampling): the slope of raw fixes is dominated by their noise for a slow or
    fixed rig (2 cm at 10 Hz is 0.3 m/s), and that slope is the offset Jacobian.
    """

    def __init__(self, gnss: GnssSeries, smooth_s: float = 1.0):
        if len(gnss) < 2:
            raise ValueError("GnssTrack needs at least two fixes")
        self.t = gnss.t
        self.xyz = _smooth(gnss.t, gnss.xyz, smooth_s) if smooth_s > 0 else gnss.xyz
        self.sigma = gnss.sigma
        self._arc: np.ndarray | None = None

    def _segment(self, t: float) -> tuple[int, float]:
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        i = min(max(i, 0), len(self.t) - 2)
        return i, (t - self.t[i]) / (self.t[i + 1] - self.t[i])

    def arc_length(self, t: float) -> float:
        """Distance travelled (m) along the (smoothed) track from its first fix to time ``t`` (clamped to the
        series)."""
        if self._arc is None:
            self._arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(self.xyz, axis=0), axis=1))]
        return float(np.interp(t, self.t, self._arc))

    def covers(self, t: float, max_gap: float = 0.5) -> bool:
        """True when ``t`` lies inside the series and the segment around it spans at most ``max_gap`` s."""
        if not self.t[0] <= t <= self.t[-1]:
            return False
        i, _ = self._segment(t)
        return bool(self.t[i + 1] - self.t[i] <= max_gap)

    def position(self, t: float) -> np.ndarray:
        i, a = self._segment(t)
        return (1.0 - a) * self.xyz[i] + a * self.xyz[i + 1]

    def velocity(self, t: float) -> np.ndarray:
        i, _ = self._segment(t)
        return (self.xyz[i + 1] - self.xyz[i]) / (self.t[i + 1] - self.t[i])

    def sigma_at(self, t: float) -> float:
        i, a = self._segment(t)
        return float(self.sigma[i] if a < 0.5 else self.sigma[i + 1])


def _smooth(t: np.ndarray, xyz: np.ndarray, window_s: float) -> np.ndarray:
    from scipy.signal import savgol_filter

    out = xyz.copy()
    dt = np.diff(t)
    step = float(np.median(dt))
    breaks = np.flatnonzero(np.abs(dt - step) > 0.25 * step) + 1
    for a, b in zip(np.r_[0, breaks], np.r_[breaks, len(t)], strict=True):
        n = int(round(window_s / step)) | 1
        n = min(n, (b - a) if (b - a) % 2 else (b - a) - 1)
        if n >= 5:
            out[a:b] = savgol_filter(xyz[a:b], n, 2, axis=0)
    return out


@dataclass
class Navigation:
    """The target's navigation sensors: GNSS in the map frame (GNSS time) and AHRS (target-clock stamps).

    ``lever_arm_sensor`` is the GNSS antenna position in the sensor frame (m); ``gnss_smooth_s`` see
    :class:`GnssTrack`.
    """

    gnss: GnssSeries | None = None
    lever_arm_sensor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ahrs: AhrsSeries | None = None
    gnss_smooth_s: float = 1.0

    def __post_init__(self) -> None:
        self.lever_arm_sensor = np.asarray(self.lever_arm_sensor, dtype=np.float64).reshape(3)
        self.track = GnssTrack(self.gnss, self.gnss_smooth_s) if self.gnss is not None and len(self.gnss) >= 2 else None
        if self.ahrs is not None and len(self.ahrs) >= 2:
            rpy = np.radians(self.ahrs.rpy_deg)
            self._ahrs_rpy = np.unwrap(rpy, axis=0)
        else:
            self._ahrs_rpy = None

    def ahrs_at(self, stamp: float, max_gap: float = 0.2) -> tuple[np.ndarray, float] | None:
        """(roll, pitch, yaw) in rad and sigma in rad at target-clock ``stamp``, or None when not covered."""
        if self._ahrs_rpy is None:
            return None
        s = self.ahrs.stamp
        i = int(np.searchsorted(s, stamp, side="right")) - 1
        if i < 0 or i >= len(s) - 1 or s[i + 1] - s[i] > max_gap:
            return None
        a = (stamp - s[i]) / (s[i + 1] - s[i])
        rpy = (1.0 - a) * self._ahrs_rpy[i] + a * self._ahrs_rpy[i + 1]
        return rpy, float(np.radians(max(self.ahrs.sigma[i], self.ahrs.sigma[i + 1])))
