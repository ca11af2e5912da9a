"""Online synchronisation: one iSAM2 update per target frame with bounded memory.

``OnlineSynchronizer.push_target(m)`` returns exactly one :class:`FrameEstimate` per pushed frame:

1. the Kalman clock tracker predicts the frame offset (``predict`` also gives the similarity stage its
   search window, :meth:`OnlineSynchronizer.predict`) and gates the frame's time match by NIS;
2. the frame's factors come from :class:`FactorBuilder` (the code path shared with the batch smoother),
   with reference rig observations buffered by :meth:`push_reference` attached when they fall in the frame;
3. ``gtsam.IncrementalFixedLagSmoother`` (iSAM2 inside; present in the GTSAM 4.3 wheel) adds them and
   marginalises every variable older than ``lag`` seconds into a prior (the rig's body offset ``L(0)``, when
   estimated, is re-stamped every frame and stays), so the number of variables and
   factors stays bounded over streams of hours (``findUnusedFactorSlots`` reuses freed factor slots);
4. the estimate and marginal covariances of ``X(k)`` and ``O(k)`` give the row.

Robustness: a frame with no measurements still gets the clock process, jitter and motion-prior factors,
so its row carries the prediction with a growing sigma (status ``unverifiable``). Should iSAM2 throw
(an indeterminate system), the synchroniser re-roots: a fresh smoother starts at the current frame with
priors from the last estimate and covariances (``n_restarts`` counts them); a frame is never skipped.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from lidar_fg.config import Config
from lidar_fg.estimation.clock import ClockConfig, ClockPrediction, ClockTracker
from lidar_fg.estimation.coupling import single_frame_offset_sigma
from lidar_fg.estimation.estimate import (
    AlternativeClock,
    FrameEstimate,
    alternative_clock,
    frame_status,
    status_reason,
    timed_by_the_map,
)
from lidar_fg.estimation.factors import MAP_BIAS_RECENT, PPM, B, D, FactorBuilder, FactorConfig, L, O, X, pose_guess
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.geometry import invert
from lidar_fg.guarantee.position import position_covariance
from lidar_fg.timing import Timings
from lidar_fg.types import FrameStatus


@dataclass
class OnlineConfig(Config):
    factors: FactorConfig = field(default_factory=FactorConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    lag: float = 2.0  # s of frames kept in the fixed-lag window (older ones are marginalised)
    relinearize_threshold: float = 1e-3
    relinearize_skip: int = 1
    factorization: str = "QR"  # "CHOLESKY" is ~2x faster but threw IndeterminateSystem on a fixed rig (probe)
    pose_covariance: bool = True  # 6x6 marginal of X(k) per frame (~0.1 ms)
    rig_max_dt: float = 0.15  # s: a buffered reference observation attaches to a frame within this of t_k
    seed_clock_sigma: float = 0.02  # s: while the tracker has not locked, seed it from the graph's offset once
    # the graph (GNSS pose-time coupling, rig sightings) knows the offset this well; 0 disables. Fitted (seeds:
    # bench/seeds.py FITTED) on online street 300 frames seed 1: assignment 24 % -> 76 %, offset RMSE 95.6 -> 80.7
    # ms (median 10 ms);
    # rooftop / playground unchanged (13.9 / 31.6 ms). `lidar-fg sync /tmp/st --mode online` + `lidar-fg eval`
    rig_buffer: int = 256  # buffered reference observations at most
    ambiguity_check: bool = True  # the gate's rejected time matches of the last ambiguity_window_s agreeing on a
    # second clock widen the sigma and make an ok frame unverifiable (estimate.alternative_clock, as offline)
    ambiguity_window_s: float = 10.0
    ambiguity_min_matches: int = 3
    ambiguity_min_share: float = 0.2

    choices = {"factorization": ("QR", "CHOLESKY")}


class OnlineSynchronizer:
    """Push target frames (and optionally reference rig observations); get one estimate per frame."""

    def __init__(self, cfg: OnlineConfig | None = None, nav: Navigation | None = None,
                 initial_pose: np.ndarray | None = None):
        self.cfg = cfg or OnlineConfig()
        self.nav = nav or Navigation()
        self.builder = FactorBuilder(self.cfg.factors, self.nav)
        self.tracker = ClockTracker(self.cfg.clock)
        self.initial_pose = initial_pose
        self.timings = Timings()
        self.n_restarts = 0
        self._smoother = self._new_smoother()
        self._rig_buffer: deque[tuple[float, np.ndarray, float]] = deque(maxlen=self.cfg.rig_buffer)
        self._last: FrameEstimate | None = None
        self._prev_T: np.ndarray | None = None  # T_map_sensor of frame k-2 (for the motion guess)
        self._prev_stamp = float("nan")
        self._bias = self._drift = 0.0
        self._bias_sigma = self.cfg.factors.prior_offset_sigma
        self._in_graph = False
        self._recent_map_cov: deque[tuple[int, np.ndarray]] = deque(maxlen=MAP_BIAS_RECENT)  # (frame, 3x3 position cov)
        self._rig_offset_in_graph = False  # L(0) inserted (estimate_rig_offset): re-stamped every frame to stay
        self._shared_in_graph: set[int] = set()  # segment variables S(j), M(j) in the graph (re-stamped while used)
        self._stamp0: float | None = None  # first frame's stamp: the segments count from it
        self._recent_matches: deque[tuple[float, float, bool]] = deque()  # (stamp, offset it implies, accepted)

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        p.relinearizeSkip = self.cfg.relinearize_skip
        p.findUnusedFactorSlots = True
        p.setFactorization(self.cfg.factorization)
        return gtsam.IncrementalFixedLagSmoother(self.cfg.lag, p)

    # --- inputs -------------------------------------------------------------------------------------------

    def predict(self, stamp: float) -> ClockPrediction:
        """Predicted offset, sigma and search window for a frame stamped ``stamp`` (before pushing it)."""
        return self.tracker.predict(stamp)

    def push_reference(self, t_ref: float, centroid_map: np.ndarray, sigma: float) -> None:
        """The reference saw the target rig at reference time ``t_ref`` (centroid in the map frame, sigma m).

        Buffered and attached to the target frame whose estimated time is within ``rig_max_dt``; the same
        observation may instead arrive in ``FrameMeasurements.rig_observations``.
        """
        self._rig_buffer.append((float(t_ref), np.asarray(centroid_map, dtype=np.float64).reshape(3), float(sigma)))

    def push_target(self, m: FrameMeasurements) -> FrameEstimate:
        """Add target frame ``m`` and return its estimate (exactly one per call, frames in stamp order)."""
        t0 = time.perf_counter()
        cfg, last = self.cfg, self._last
        if last is not None and m.stamp <= last.stamp:
            raise ValueError(f"frame {m.frame}: stamp {m.stamp} does not increase (previous {last.stamp})")
        self.tracker.predict(m.stamp)
        gate = None
        if m.has_time_match:
            gate = self.tracker.gate(m.offset_peak, m.offset_sigma)
        else:
            self.tracker.miss(widen=m.offset_on_edge)
        accepted = gate is not None and gate.accepted
        if accepted and gate.sigma != m.offset_sigma:  # the tracker's scale of the recent matches
            m = replace(m, offset_sigma=gate.sigma)
        dt = 0.0 if last is None else m.stamp - last.stamp
        if accepted or last is None or self.tracker.n_matches == 0 and not self._in_graph:
            offset_guess = self.tracker.bias
        else:
            offset_guess = self._bias + self._drift * dt
        drift_guess = self.tracker.drift if last is None or (gate is not None and gate.step) else self._drift
        T_prev = None if last is None else last.T_map_sensor
        motion = None if self._prev_T is None or T_prev is None else invert(self._prev_T) @ T_prev
        T_guess = pose_guess(m, self.nav, offset_guess, T_prev, motion)

        t_k = m.stamp + offset_guess
        while self._rig_buffer and self._rig_buffer[0][0] < t_k - cfg.rig_max_dt:
            self._rig_buffer.popleft()
        attach = [o for o in self._rig_buffer if abs(o[0] - t_k) <= cfg.rig_max_dt]
        for o in attach:
            self._rig_buffer.remove(o)
        if attach:
            m = FrameMeasurements(**{**m.__dict__, "rig_observations": [*m.rig_observations, *attach]})

        def rig_velocity(t_c: float) -> np.ndarray:
            if self.nav.track is not None and self.nav.track.covers(t_c):
                return self.nav.track.velocity(t_c)
            if self._prev_T is not None and T_prev is not None and last.stamp > self._prev_stamp:
                return (T_prev[:3, 3] - self._prev_T[:3, 3]) / (last.stamp - self._prev_stamp)
            return np.zeros(3)

        first = not self._in_graph
        restart_priors = None
        if first and last is not None:  # re-rooting after a failure
            restart_priors = (max(self._bias_sigma, 1e-4), cfg.factors.prior_drift_sigma,
                              last.pose_covariance if last.pose_covariance is not None else np.diag([1.0] * 6))
        self._stamp0 = m.stamp if self._stamp0 is None else self._stamp0
        sys_key, bias_key = self._segment_variables(m, accepted)
        ff = self.builder.frame(m, first=first, dt=dt, offset_guess=offset_guess, drift_guess=drift_guess,
                                T_guess=T_guess, T_prev_curr_guess=motion, accept_match=accepted,
                                step=gate is not None and gate.step, rig_velocity=rig_velocity,
                                initial_pose=self.initial_pose, restart_priors=restart_priors,
                                map_bias_key=bias_key, systematic_key=sys_key)
        keys = [X(m.frame), O(m.frame), B(m.frame)] + ([D(m.frame)] if cfg.factors.estimate_drift else [])
        keys += self._rig_offset_key(ff) + self._segment_keys(ff, m, sys_key, bias_key, offset_guess)
        stamps = {k: m.stamp for k in keys}
        t1 = time.perf_counter()
        try:
            self._smoother.update(ff.graph, ff.values, stamps)
            self._updated(keys)
            est = self._estimate(m, ff.used, gate)
        except RuntimeError:
            est = self._restart(m, ff, gate, T_guess, offset_guess, drift_guess)
        if self.tracker.n_matches == 0 and 0 < self._bias_sigma < cfg.seed_clock_sigma:
            self.tracker.seed(self._bias, self._bias_sigma, self._drift)
        t2 = time.perf_counter()
        self.timings.add("online.factors", t1 - t0)
        self.timings.add("online.isam2_and_marginals", t2 - t1)
        self.timings.add("online.frame", t2 - t0)
        self._prev_T = None if last is None else last.T_map_sensor
        self._prev_stamp = float("nan") if last is None else last.stamp
        self._last = est
        return est

    def _rig_offset_key(self, ff) -> list[int]:
        """The rig's body offset ``L(0)`` (``FactorConfig.estimate_rig_offset``): inserted with its prior with the
        first rig sighting, then re-stamped with every frame so that the fixed-lag window never marginalises it."""
        if not self.cfg.factors.estimate_rig_offset:
            return []
        if not self._rig_offset_in_graph:
            if not ff.used["rig"]:
                return []
            ff.graph.add(self.builder.rig_offset_prior())
            ff.values.insertPoint3(L(0), self.builder.rig_offset_sensor)
        return [L(0)]  # in the graph once an update with it succeeds (:meth:`_updated`)

    def _segment_variables(self, m: FrameMeasurements, accepted: bool):
        """The keys of the segment's shared match error ``S(j)`` (an accepted match with a pose gradient) and
        registration bias ``M(j)`` (a registered frame) that frame ``m`` uses, None where it uses none."""
        sys_key = self.builder.systematic_key(m.stamp, self._stamp0) if (
            accepted and self.builder.shares_systematic(m)) else None
        return sys_key, self.builder.map_bias_key(m.stamp) if m.has_map else None

    def _segment_keys(self, ff, m: FrameMeasurements, sys_key: int | None, bias_key: int | None,
                      offset_guess: float) -> list[int]:
        """The segment's shared variables (:meth:`FactorBuilder.systematic_key`, ``map_bias_key``): inserted with their
        priors on first use (``M(j)``'s from the last ``MAP_BIAS_RECENT`` registrations) and re-stamped with every
        frame of their segment, so the lag window keeps them while it lasts; a past segment's leave with the lag
        (segments only move forward: ``S`` in time, ``M`` along the track)."""
        if m.has_map and not (self._recent_map_cov and self._recent_map_cov[-1][0] == m.frame):  # once per frame
            self._recent_map_cov.append((m.frame, position_covariance(m.map_information, m.T_map_sensor[:3, :3])))
        current = {key for key in (sys_key, bias_key) if key is not None}
        segment = {"s": self.builder.segment(m.stamp, self._stamp0)}
        if self.builder.models_map_bias:
            segment["m"] = gtsam.Symbol(self.builder.map_bias_key(m.stamp)).index()
        self._shared_in_graph = {k for k in self._shared_in_graph
                                 if gtsam.Symbol(k).index() == segment.get(chr(gtsam.Symbol(k).chr()))}
        gradient, recent = m.offset_pose_gradient, [c for _, c in self._recent_map_cov]
        match_cov = self.builder.match_position_covariance(m, offset_guess) if sys_key is not None else None
        priors = ((sys_key, lambda k: self.builder.systematic_prior(k, gradient, None, match_cov), 0.0),
                  (bias_key, lambda k: self.builder.map_bias_prior(k, recent), gtsam.Pose3()))
        for key, prior, value in priors:
            if key is not None and key not in self._shared_in_graph:
                ff.graph.add(prior(key))
                ff.values.insert(key, value)
        return sorted(current | self._shared_in_graph)

    def _updated(self, keys: list[int]) -> None:
        self._in_graph = True
        self._rig_offset_in_graph = self._rig_offset_in_graph or L(0) in keys
        self._shared_in_graph.update(k for k in keys if chr(gtsam.Symbol(k).chr()) in "sm")

    # --- outputs ------------------------------------------------------------------------------------------

    def _estimate(self, m: FrameMeasurements, used: dict, gate) -> FrameEstimate:
        s, k = self._smoother, m.frame
        pose = s.calculateEstimatePose3(X(k)).matrix()
        offset = s.calculateEstimateDouble(O(k))
        self._bias = s.calculateEstimateDouble(B(k))
        if self.cfg.factors.estimate_drift:
            self._drift = s.calculateEstimateDouble(D(k)) * PPM
        off_var = float(s.marginalCovariance(O(k))[0, 0])
        self._bias_sigma = float(np.sqrt(max(off_var - self.cfg.factors.jitter_sigma**2, 0.0)))
        cov = s.marginalCovariance(X(k)) if self.cfg.pose_covariance else None
        st = frame_status(used, m.has_time_match)
        sigma = float(np.sqrt(off_var))
        if timed_by_the_map(used):  # not better than its own registration and GNSS (M(j) does not say all of
            # it: the trajectory's shape still ties a shared translation to the clock)
            sigma = max(sigma, single_frame_offset_sigma(m, self.nav, offset, self.cfg.factors))
        reason = status_reason(st, m)
        alternative = self._alternative(m, used, pose, offset) if self.cfg.ambiguity_check else None
        if alternative is not None:
            sigma = float(np.hypot(sigma, alternative.sigma))
            if st == FrameStatus.OK:
                st, reason = FrameStatus.UNVERIFIABLE, alternative.describe()
        return FrameEstimate(m.frame, m.stamp, offset, sigma, pose, cov, st,
                             nis=float("nan") if gate is None else gate.nis, used=used, reason=reason)

    def _alternative(self, m: FrameMeasurements, used: dict, T_map_sensor: np.ndarray,
                     offset: float) -> AlternativeClock | None:
        """The second clock the gate's rejected matches of the last ``ambiguity_window_s`` agree on
        (:func:`~lidar_fg.estimation.estimate.alternative_clock`; each match's offset at the pose estimated when it
        came, less the current clock extrapolated to its stamp), or None."""
        cfg = self.cfg
        if m.has_time_match:
            implied = self.builder.match_offset(m, T_map_sensor[:3, 3], offset)
            self._recent_matches.append((m.stamp, implied, bool(used.get("time_match"))))
        while self._recent_matches and self._recent_matches[0][0] < m.stamp - cfg.ambiguity_window_s:
            self._recent_matches.popleft()
        d_acc, d_rej = [], []
        for stamp, implied, accepted in self._recent_matches:
            (d_acc if accepted else d_rej).append(implied - (self._bias + self._drift * (stamp - m.stamp)))
        return alternative_clock(d_acc, d_rej, cfg.ambiguity_min_matches, cfg.ambiguity_min_share)

    def _restart(self, m: FrameMeasurements, ff, gate, T_guess: np.ndarray, offset_guess: float,
                 drift_guess: float) -> FrameEstimate:
        """Re-root on a fresh smoother at this frame, priors from the last estimate; else the prediction."""
        self.n_restarts += 1
        self._smoother = self._new_smoother()
        self._in_graph = self._rig_offset_in_graph = False
        self._shared_in_graph = set()
        last = self._last
        cov = last.pose_covariance if last is not None and last.pose_covariance is not None else np.eye(6)
        priors = (max(self._bias_sigma, 1e-4), self.cfg.factors.prior_drift_sigma, cov)
        accepted = gate is not None and gate.accepted
        sys_key, bias_key = self._segment_variables(m, accepted)
        ff2 = self.builder.frame(m, first=True, dt=0.0, offset_guess=offset_guess, drift_guess=drift_guess,
                                 T_guess=T_guess, T_prev_curr_guess=None, accept_match=accepted, restart_priors=priors,
                                 map_bias_key=bias_key, systematic_key=sys_key)
        keys = [X(m.frame), O(m.frame), B(m.frame)] + ([D(m.frame)] if self.cfg.factors.estimate_drift else [])
        keys += self._rig_offset_key(ff2) + self._segment_keys(ff2, m, sys_key, bias_key, offset_guess)
        try:
            self._smoother.update(ff2.graph, ff2.values, {k: m.stamp for k in keys})
            self._updated(keys)
            return self._estimate(m, ff2.used, gate)
        except RuntimeError:
            self._smoother = self._new_smoother()
            sigma = float(np.hypot(self._bias_sigma, self.cfg.factors.jitter_sigma))
            st = frame_status({}, m.has_time_match)
            why = m.problem or "the estimator failed to restart on this frame"
            return FrameEstimate(m.frame, m.stamp, offset_guess, sigma, T_guess, cov, st, used={},
                                 reason=f"{why}; estimate from the clock prediction")

    # --- introspection ------------------------------------------------------------------------------------

    @property
    def n_variables(self) -> int:
        return int(self._smoother.getLinearizationPoint().size())

    @property
    def n_factors(self) -> int:
        return int(self._smoother.getFactors().nrFactors())

    @property
    def n_factor_slots(self) -> int:
        return int(self._smoother.getFactors().size())

    def __repr__(self) -> str:
        f = "-" if self._last is None else self._last.frame
        return (f"OnlineSynchronizer(last_frame={f}, variables={self.n_variables}, factors={self.n_factors}, "
                f"lag={self.cfg.lag} s, restarts={self.n_restarts}, clock_steps={self.tracker.n_steps})")
