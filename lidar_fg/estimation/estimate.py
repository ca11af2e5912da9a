"""The per-frame result of both modes and the status rule.

Status (``sync.csv``, ``docs/formats.md``), decided on the evidence that entered the frame:

* ``ok``: the frame is tied to the trusted reference by an accepted time match or a rig observation;
* ``rejected``: the frame's time match was rejected as an outlier (NIS gate) and nothing else from the
  reference tied it; its estimate comes from the clock model and the other factors;
* ``unverifiable``: no reference evidence at all (an outage, an uninformative match), or a pose that rests
  on a global registration the reference does not verify (:func:`with_unverified_pose`). GNSS alone does
  not make a frame ``ok``: it is the untrusted target's own sensor.

Every frame gets an estimate (offset, pose and their sigmas), whatever its status.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from lidar_fg.geometry import orthonormalised, xyz_quat_from_T
from lidar_fg.io.outputs import SyncRow
from lidar_fg.types import FrameStatus


def frame_status(used: dict, had_match: bool) -> FrameStatus:
    """``ok`` when reference evidence tied the frame (an accepted time match or a rig sighting), ``rejected`` when
    its match failed the gate and nothing else tied it, else ``unverifiable``."""
    if used.get("time_match") or used.get("rig", 0) > 0:
        return FrameStatus.OK
    return FrameStatus.REJECTED if had_match else FrameStatus.UNVERIFIABLE


def timed_by_the_map(used: dict) -> bool:
    """Whether the frame's clock rests on its map registration alone, so that its sigma is at least that
    registration's own (:func:`~lidar_fg.estimation.coupling.single_frame_offset_sigma`): no accepted time match, and
    no rig sighting or GNSS beside it. With GNSS a sighting does not time the frame: the reference saw the rig at
    ``c`` at its time ``t_c`` and GNSS puts the sensor at ``g(t_c)`` whatever the offset, so the pair fixes the rig's
    body offset and the clock it seems to carry is the registration's (rooftop development seed 21, 40 frames: 36
    frames on sightings alone, 595 ms off with a 79 ms sigma; with the floor a median of 342 ms, offset NEES 17)."""
    return not used.get("time_match") and (not used.get("rig", 0) or bool(used.get("gnss")))


@dataclass
class AlternativeClock:
    """A second clock the gate's rejected time matches agree on (:func:`alternative_clock`): ``delta`` (s) from the
    estimated clock, their robust ``spread`` (s), how many were rejected and accepted."""

    delta: float
    spread: float
    n_rejected: int
    n_accepted: int

    @property
    def sigma(self) -> float:
        """The standard deviation the two clocks add as a mixture weighted by their matches: ``sqrt(p (1 - p))
        |delta|``, p the rejected share."""
        p = self.n_rejected / (self.n_rejected + self.n_accepted)
        return float(np.sqrt(p * (1.0 - p)) * abs(self.delta))

    def describe(self) -> str:
        return (f"ambiguous clock: {self.n_rejected} time matches the gate rejected agree on a clock "
                f"{1e3 * self.delta:+.0f} ms from the {self.n_accepted} accepted ones (spread "
                f"{1e3 * self.spread:.0f} ms); sigma widened by {1e3 * self.sigma:.0f} ms")


def alternative_clock(accepted: Sequence[float], rejected: Sequence[float], min_matches: int = 3,
                      min_share: float = 0.2) -> AlternativeClock | None:
    """The second clock the rejected matches support, from each informative match's offset less the estimated clock
    (s; accepted and rejected by the gate): None unless at least ``min_matches`` and ``min_share`` of the matches were
    rejected and their robust spread (1.4826 MAD) is under half their median distance from the clock (scattered
    outliers do not form a cluster); none either without an accepted match (nothing to be ambiguous with)."""
    n_acc, n_rej = len(accepted), len(rejected)
    if not n_acc or n_rej < min_matches or n_rej < min_share * (n_acc + n_rej):
        return None
    d = np.asarray(rejected, float)
    delta = float(np.median(d))
    spread = 1.4826 * float(np.median(np.abs(d - delta)))
    if spread >= 0.5 * abs(delta):
        return None
    return AlternativeClock(delta, spread, n_rej, n_acc)


def status_reason(status: FrameStatus, m) -> str:
    """The ``reason`` of a row that is not ``ok`` (``""`` for ``ok``): the frame's own problem first, then
    what the reference evidence lacked. ``m``: the frame's :class:`~lidar_fg.estimation.FrameMeasurements`."""
    if status == FrameStatus.OK:
        return ""
    if m.problem:
        return m.problem + "; estimate from the clock model"
    if status == FrameStatus.REJECTED:
        return "time match rejected as an outlier (gate); estimate from the clock model"
    if m.offset_peak is not None and m.offset_on_edge:
        return "best time match on the edge of the search window (the clock may lie outside it); no rig sighting"
    if m.offset_peak is not None and not m.offset_informative:
        return "time match not informative (flat or ambiguous similarity); no rig sighting"
    return "no time match and no rig sighting from the reference"


@dataclass
class FrameEstimate:
    """Estimate for one target frame: offset (s) and sigma, ``T_map_sensor`` and its 6x6 covariance
    ([rot, trans], right perturbation), status, the time-match NIS and which factors were used."""

    frame: int
    stamp: float
    offset: float
    offset_sigma: float
    T_map_sensor: np.ndarray
    pose_covariance: np.ndarray | None
    status: FrameStatus
    nis: float = float("nan")
    used: dict = field(default_factory=dict)
    reason: str = ""  # why the status is not ``ok`` (``status_reason``)

    @property
    def t_est(self) -> float:
        return self.stamp + self.offset

    @property
    def position_sigma(self) -> np.ndarray:
        if self.pose_covariance is None:
            return np.full(3, np.nan)
        return np.sqrt(np.diag(self.pose_covariance)[3:])

    def to_sync_row(self, origin_world: np.ndarray | None = None, ref_times: np.ndarray | None = None,
                    similarity: float = float("nan")) -> SyncRow:
        """The ``sync.csv`` row; poses go back to the world frame (``origin_world`` = map origin)."""
        T = self.T_map_sensor
        if T is None or not np.all(np.isfinite(T)):
            xyz, q = np.full(3, np.nan), np.full(4, np.nan)
        else:
            xyz, q = xyz_quat_from_T(orthonormalised(T))
            if origin_world is not None:
                xyz = xyz + np.asarray(origin_world, dtype=np.float64).reshape(3)
        ref_frame = -1
        if ref_times is not None and len(ref_times) and np.isfinite(self.t_est):
            ref_frame = int(np.argmin(np.abs(np.asarray(ref_times) - self.t_est)))
        return SyncRow(frame=self.frame, stamp=self.stamp, t_est=self.t_est, offset=self.offset,
                       offset_sigma=self.offset_sigma, ref_frame=ref_frame, similarity=similarity,
                       x=xyz[0], y=xyz[1], z=xyz[2], qx=q[0], qy=q[1], qz=q[2], qw=q[3], status=self.status.value,
                       reason=self.reason)

    def __repr__(self) -> str:
        s = self.position_sigma
        return (f"FrameEstimate(frame={self.frame}, offset={self.offset * 1e3:.2f}+-{self.offset_sigma * 1e3:.2f} ms, "
                f"xyz={np.round(self.T_map_sensor[:3, 3], 3).tolist()}, sigma_xyz={np.round(s, 4).tolist()}, "
                f"status={self.status.value})")


#: the sigma of a yaw known to be nowhere in particular (uniform on the circle), rad
FREE_YAW_SIGMA = float(np.pi / np.sqrt(3.0))
#: rad, roll and pitch of a levelled pose put at an unverified place: the ground there may tilt otherwise (a 10 %
#: grade is 5.7 deg)
UNVERIFIED_TILT_SIGMA = 0.1


def with_unverified_pose(est: FrameEstimate, problem: str, sigma_m: float, offset_sigma_s: float,
                         free_attitude: bool = False) -> FrameEstimate:
    """The estimate of a frame whose pose rests on a global registration the reference does not verify (it may
    have picked the wrong place: randomised evaluation seed 1003 was 29 m and 177 deg off with centimetre
    sigmas). ``unverifiable`` with ``problem`` as the reason; its pose covariance widened by a position
    sigma of ``sigma_m`` on each axis (the reference's reach), a free yaw and ``UNVERIFIED_TILT_SIGMA`` of roll and
    pitch (``free_attitude``: free on every axis, for a moving target whose attitude no levelling holds), its offset
    sigma at least ``offset_sigma_s`` (the clock prior: time matches at a wrong pose are no evidence)."""
    T = est.T_map_sensor
    cov = est.pose_covariance  # a frame without a pose keeps its (absent) covariance
    if T is not None and np.all(np.isfinite(T)):
        cov = np.zeros((6, 6)) if cov is None else np.nan_to_num(np.asarray(cov, float))
        R = T[:3, :3]
        tilt = FREE_YAW_SIGMA if free_attitude else UNVERIFIED_TILT_SIGMA
        widen = np.diag([tilt**2, tilt**2, FREE_YAW_SIGMA**2])  # map axes
        cov[:3, :3] += R.T @ widen @ R  # in the sensor frame (right perturbation)
        cov[3:, 3:] += sigma_m**2 * np.eye(3)
    reason = "; ".join(r for r in (problem, est.reason) if r)
    return replace(est, pose_covariance=cov, status=FrameStatus.UNVERIFIABLE, reason=reason,
                   offset_sigma=float(np.fmax(est.offset_sigma, offset_sigma_s)))  # (NaN: not estimated)
