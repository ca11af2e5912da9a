"""Kalman-tracked clock: a filterpy ``KalmanFilter`` on [bias (s), drift (s/s)] fed by time matches.

It predicts the offset of the next frame (and so the search window of the similarity stage) and gates
time matches by their normalised innovation squared (NIS) against a chi-square threshold. The factor
graph is the estimator of record (``docs/design.md`` section 4); this filter serves prediction and gating.

Model (the same as the graph's, :mod:`lidar_fg.estimation.factors`): the bias follows an integrated
random walk; a match measures the frame offset ``bias + jitter`` with variance ``sigma^2 + jitter^2``.

Acquisition: the first lock needs ``reinit_after`` mutually consistent matches (so that one wrong match
cannot capture the filter); until then matches are reported as not accepted.

NTP steps and wrong locks. A step makes every following match fail the gate. Rule: keep the rejected
matches of the current run of consecutive rejections (an
accepted match ends the run; uninformative frames neither extend nor end it). When the last
``reinit_after`` rejected matches agree with each other (chi-square of their spread about their weighted
mean, drift-corrected, below the ``consistency_p`` quantile), the filter is re-initialised at that mean
with covariance ``reinit_inflation`` x the mean's variance (+ jitter) on the bias and the drift
variance kept, and :meth:`gate` reports ``step=True`` so the graph loosens its clock link. A run further than
``max_step_s`` from the track is still a clock step when the frame stamps account for it (:meth:`explains`):
a clock that steps changes the stamps, not the sweeps, so the true time between the last accepted frame and
the run's first, ``(s_b + O_b) - (s_a + O_a)``, is still a whole number of sweep periods, at least one per
frame between them. Content delayed or replayed under regular stamps breaks that (a 100 ms delay at 10 Hz puts
two frames at the same true time). Matches too uncertain for that (the tolerance a quarter period or more)
explain nothing. While matches
are being rejected or missing, the search window widens (x ``window_growth`` per such frame) so that
the similarity stage can find the new peak after a step.

Scale. :attr:`ClockTracker.match_scale` is the robust scatter of the recent accepted innovations beyond their
predicted sigmas (>= 1, :mod:`lidar_fg.estimation.scale`); the gate and the online graph take each match with its
sigma times that scale (``GateResult.sigma``): matches that scatter more than they claim count for less. The step
rule keeps the matches' own sigmas.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv

from lidar_fg.config import Config
from lidar_fg.estimation.factors import clock_process_covariance
from lidar_fg.estimation.scale import mad_scale


def chi2_ppf(p: float, dof: float) -> float:
    """The chi-square quantile (``scipy.stats.chi2.ppf``'s own formula, without importing scipy.stats)."""
    return float(2.0 * gammaincinv(dof / 2.0, p))


@dataclass
class ClockConfig(Config):
    """Kalman clock tracker; noise values default to those of :class:`FactorConfig`."""

    clock_bias_rw: float = 1e-4  # s/sqrt(s)
    clock_drift_rw: float = 1e-7  # (s/s)/sqrt(s)
    jitter_sigma: float = 2e-3  # s
    prior_offset: float = 0.0  # s: before the first match
    prior_offset_sigma: float = 0.5  # s
    prior_drift_sigma: float = 5e-5  # s/s
    gate_p: float = 0.997  # NIS gate: chi2(1) quantile (0.997 ~ 3 sigma)
    window_sigmas: float = 4.0  # search window half-width in predicted sigmas
    window_min_half_width: float = 0.01  # s
    window_max_half_width: float = 0.6  # s
    window_growth: float = 2.0  # half-width factor per frame without an accepted match (after a rejection)
    reinit_after: int = 3  # consistent rejected matches that re-initialise the filter
    consistency_p: float = 0.99
    reinit_inflation: float = 4.0
    max_step_s: float = float("inf")  # a consistent run further than this from the track is not a clock step,
    # unless the stamps account for it (``explained_step_sigmas``; 0: never)
    explained_step_sigmas: float = 4.0  # tolerance of :meth:`ClockTracker.explains`, in sigmas of the time gap
    explained_max_tolerance: float = 0.25  # ... and the largest tolerance that still explains, in sweep periods
    max_innovation_s: float = float("inf")  # a match further than this from the prediction is never accepted
    rescale_matches: bool = True  # gate (and online, hand the graph) each match with sigma x the innovations' scale
    scale_window: int = 50  # accepted matches whose innovations the scale is estimated from
    scale_min_matches: int = 5  # fewer: scale 1


@dataclass
class ClockPrediction:
    """Predicted frame offset at a stamp, its sigma (bias + jitter) and the search window (offsets, s)."""

    stamp: float
    offset: float
    sigma: float
    window: tuple[float, float]


@dataclass
class GateResult:
    """Verdict on one time match: accepted, NIS (NaN when not tested), whether the filter re-initialised."""

    accepted: bool
    nis: float
    threshold: float
    step: bool = False
    run_start: float | None = None  # on a re-initialisation: stamp of the first match of the consistent run
    explained: bool = False  # a step beyond ``max_step_s`` that the stamps account for
    sigma: float = float("nan")  # the match's sigma as gated: its own x :attr:`ClockTracker.match_scale`


class ClockTracker:
    """Predict / gate / update on [bias, drift]; see the module docstring for the NTP-step rule."""

    def __init__(self, cfg: ClockConfig | None = None):
        self.cfg = c = cfg or ClockConfig()
        from filterpy.kalman import KalmanFilter  # here: filterpy.kalman imports scipy.stats (0.7 s at CLI start-up)

        self.kf = KalmanFilter(dim_x=2, dim_z=1)
        self.kf.x = np.array([[c.prior_offset], [0.0]])
        self.kf.P = np.diag([c.prior_offset_sigma**2, c.prior_drift_sigma**2])
        self.kf.H = np.array([[1.0, 0.0]])
        self.stamp: float | None = None
        self.threshold = chi2_ppf(c.gate_p, 1)
        self.n_matches = 0
        self._rejected: deque[tuple[float, float, float, int]] = deque(maxlen=max(c.reinit_after, 1))
        self._misses = 0  # frames since the last accepted match (when at least one was rejected)
        self.n_steps = 0
        self.n_frames = 0  # frames seen (distinct stamps passed to predict)
        self._gaps: deque[float] = deque(maxlen=201)  # recent stamp spacings: the sweep period is their median
        self._last_accepted: tuple[float, int, float, float] | None = None  # stamp, frame, offset, variance
        self._innovations: deque[float] = deque(maxlen=max(c.scale_window, 1))  # by their predicted sigma

    @property
    def bias(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def drift(self) -> float:
        return float(self.kf.x[1, 0])

    @property
    def sigma(self) -> float:
        """Standard deviation of the current frame offset (the bias's and the jitter)."""
        return float(np.sqrt(self.kf.P[0, 0] + self.cfg.jitter_sigma**2))

    def predict(self, stamp: float) -> ClockPrediction:
        """Propagate to ``stamp`` (no-op for the same stamp) and return the predicted frame offset."""
        c = self.cfg
        if self.stamp is None or stamp > self.stamp:
            self.n_frames += 1
        if self.stamp is not None and stamp > self.stamp:
            dt = stamp - self.stamp
            self._gaps.append(dt)
            self.kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            self.kf.Q = clock_process_covariance(dt, c.clock_bias_rw**2, c.clock_drift_rw**2)
            self.kf.predict()
        self.stamp = stamp if self.stamp is None else max(self.stamp, stamp)
        sigma = self.sigma
        half = max(c.window_min_half_width, c.window_sigmas * sigma)
        if self._misses:
            half *= c.window_growth ** min(self._misses, 30)
        half = min(half, c.window_max_half_width)
        return ClockPrediction(stamp, self.bias, sigma, (self.bias - half, self.bias + half))

    def nis(self, peak: float, sigma: float) -> float:
        """NIS of a match against the current prediction (without updating)."""
        S = self.kf.P[0, 0] + sigma**2 + self.cfg.jitter_sigma**2
        return float((peak - self.bias) ** 2 / S)

    @property
    def match_scale(self) -> float:
        """How much the recent matches scatter beyond their sigmas (>= 1): the robust scale
        (:func:`lidar_fg.estimation.scale.mad_scale`) of the innovations of the last ``scale_window`` accepted
        matches, each whitened by its predicted sigma (prediction, match and jitter); 1 until ``scale_min_matches``
        were accepted, or when ``rescale_matches`` is off. Rejected matches do not count: a delay attack's run of
        rejected matches would otherwise widen the gate until it lets the delayed clock in."""
        c = self.cfg
        if not c.rescale_matches or len(self._innovations) < c.scale_min_matches:
            return 1.0
        return mad_scale(np.array(self._innovations))

    def gate(self, peak: float, sigma: float) -> GateResult:
        """Gate the match (peak, sigma x :attr:`match_scale`, the scale as it stood before this match) at the current
        stamp; update the filter when it is accepted. The result's ``sigma`` is that scaled sigma, for the factor
        graph. The step rule (:meth:`_reinit`) judges a run of rejected matches by their own sigmas: scaled, a run of
        wrong matches looked consistent (rooftop seed 1: a spurious step, 49 ms off)."""
        c = self.cfg
        used_sigma = sigma * self.match_scale
        R = np.array([[used_sigma**2 + c.jitter_sigma**2]])
        x0, P0 = self.kf.x.copy(), self.kf.P.copy()
        self.kf.update(np.array([[peak]]), R=R)
        nis = (self.kf.y.T @ self.kf.SI @ self.kf.y).item()
        close = abs(peak - float(x0[0, 0])) <= c.max_innovation_s
        if self.n_matches > 0 and nis <= self.threshold and close:
            self._innovations.append((peak - float(x0[0, 0])) / np.sqrt(P0[0, 0] + sigma**2 + c.jitter_sigma**2))
            self.n_matches += 1
            self._rejected.clear()
            self._misses = 0
            self._accepted()
            return GateResult(True, nis, self.threshold, sigma=used_sigma)
        self.kf.x, self.kf.P = x0, P0
        self._misses += 1
        self._rejected.append((float(self.stamp), float(peak), float(sigma), self.n_frames))
        if len(self._rejected) >= c.reinit_after:
            acquiring = self.n_matches == 0
            run_start = self._rejected[0][0]
            explained = self._reinit()
            if explained is not None:
                self.n_matches += 1
                self.n_steps += 0 if acquiring else 1
                self._accepted()
                return GateResult(True, nis, self.threshold, step=not acquiring, run_start=run_start,
                                  explained=explained, sigma=used_sigma)
        return GateResult(False, nis, self.threshold, sigma=used_sigma)

    @property
    def period(self) -> float:
        """The sweep period: the median spacing of the recent stamps (NaN before two frames)."""
        return float(np.median(self._gaps)) if self._gaps else float("nan")

    def explains(self, stamp: float, frame: int, offset: float, sigma: float) -> bool:
        """Do the stamps account for a change of the offset to ``offset`` (sigma) at the frame ``frame`` stamped
        ``stamp``, since the last accepted match: is the true time between the two a whole number of sweep
        periods, at least one per frame between them, within ``explained_step_sigmas``?"""
        c = self.cfg
        P = self.period
        if self._last_accepted is None or not np.isfinite(P) or c.explained_step_sigmas <= 0:
            return False
        s_a, f_a, o_a, var_a = self._last_accepted
        gap = (stamp + offset) - (s_a + o_a)
        n = int(np.round(gap / P))
        tol = c.explained_step_sigmas * np.sqrt(var_a + sigma**2 + 2 * c.jitter_sigma**2)
        # a gap drawn at random lies within tol of a whole number of periods with probability 2 tol / P: from a
        # quarter period on the stamps cannot tell a step from a delay (rooftop dev seed 202: three matches of
        # sigma 22-29 ms, tol 100 ms > P, "explained" a 75 ms step of a clock that had none)
        if tol >= c.explained_max_tolerance * P:
            return False
        return n >= frame - f_a and abs(gap - n * P) <= tol

    def _accepted(self) -> None:
        self._last_accepted = (float(self.stamp), self.n_frames, self.bias, float(self.kf.P[0, 0]))

    def seed(self, bias: float, sigma: float, drift: float) -> None:
        """Acquire from an outside estimate (the factor graph's offset from GNSS / rig sightings) instead of
        waiting for three consistent time matches: from now on matches are gated against it."""
        self.kf.x = np.array([[bias], [drift]])
        self.kf.P = np.diag([sigma**2, max(self.kf.P[1, 1], self.cfg.prior_drift_sigma**2 / 4)])
        self.n_matches = max(self.n_matches, 1)
        self._rejected.clear()
        self._misses = 0
        if self.stamp is not None:
            self._accepted()

    def miss(self, widen: bool = False) -> None:
        """A frame without an informative match: widens the window after a rejection, or when ``widen`` (the
        match's best offset lay on the window's edge: the clock may have left the window)."""
        if self._misses or widen:
            self._misses += 1

    def _reinit(self) -> bool | None:
        """Re-initialise on the consistent run of rejected matches: None when it is refused (inconsistent, or a step
        beyond ``max_step_s`` the stamps do not account for), else whether the stamps had to explain it."""
        c = self.cfg
        s = np.array([r[0] for r in self._rejected])
        z = np.array([r[1] for r in self._rejected]) + self.drift * (self.stamp - s)  # to the current stamp
        w = 1.0 / (np.array([r[2] for r in self._rejected]) ** 2 + c.jitter_sigma**2)
        mean = float(np.sum(w * z) / np.sum(w))
        spread = float(np.sum(w * (z - mean) ** 2))
        if spread > chi2_ppf(c.consistency_p, len(z) - 1):
            return None
        explained = False
        if self.n_matches > 0 and abs(mean - self.bias) > c.max_step_s:
            s_b, z_b, sig_b, f_b = self._rejected[0]
            if not self.explains(s_b, f_b, z_b, sig_b):
                return None
            explained = True
        var = 1.0 / np.sum(w) + c.jitter_sigma**2
        self.kf.x = np.array([[mean], [self.drift]])
        self.kf.P = np.diag([c.reinit_inflation * var, max(self.kf.P[1, 1], c.prior_drift_sigma**2 / 4)])
        self._rejected.clear()
        self._misses = 0
        return explained
