"""Time tampering: the offset track (Kalman, filterpy) against each frame's time-match likelihood.

A causal :class:`~lidar_fg.estimation.clock.ClockTracker` predicts each frame's offset from the past
matches and gates them; it accepts a consistent jump as a clock step up to ``max_clock_step_s``, and beyond
only when the frame stamps account for it (:meth:`~lidar_fg.estimation.clock.ClockTracker.explains`: a clock
that steps moves the stamps, the sweeps stay a whole number of periods apart), so a replay or delay (a jump of
the *content* time under regular stamps) keeps being measured against the true clock, while a legitimate NTP
step of any size is followed, and the frames of its run are measured against the stepped clock.

Two sources of evidence about a frame's time:

* per frame with an informative match, the innovation's NIS, the refined match against the predicted
  offset with both variances, bounded by the generalised likelihood ratio of the time-match curve
  ``-2 log L(predicted) / L(peak)`` (:func:`time_statistic`): chi-square(1)-like near the peak, bounded by
  the curve's contrast far from it (a flat, ambiguous frame cannot accuse);
* for a moving rig with GNSS, the pose-time residual: where the frame's content (its G-ICP pose) puts the
  antenna against where the GNSS track has it at the frame's estimated time (2 dof, horizontal).

Each is scaled to chi-square units by its median over the sequence (heavy tails: wrong matches on clean
frames are common); ``time_nis`` tests their sum per frame (dof 1 + 2); ``time_cusum`` accumulates
``z - k dof`` (Page's CUSUM), with its threshold and p-values from a block bootstrap of the clean frames
(blocks chosen from their correlation), so a sustained shift too small for one frame is flagged within a few
frames and a clean error that persists for a few frames is not.

``duplicate`` flags a frame whose points are byte-identical to an earlier frame's (a frozen or replayed
buffer: a real sensor never measures the same cloud twice).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.guarantee.likelihood import OffsetLikelihood
from lidar_fg.integrity.config import IntegrityConfig
from lidar_fg.integrity.stats import ScaledChi2Null, TestResult, block_length, stationary_bootstrap


@dataclass
class TimeEvidence:
    predicted: np.ndarray  # (K,) offset predicted before each frame's match, s
    predicted_sigma: np.ndarray  # (K,)
    glr: np.ndarray  # (K,) NaN where the frame has no informative match
    measured: np.ndarray  # (K,) the match's peak, NaN where not informative
    accepted: np.ndarray  # (K,) bool: the tracker accepted the match
    pose_time: np.ndarray | None = None  # (K,) squared horizontal GNSS-vs-registration residual (m^2), NaN: none


def glr_at(lik: OffsetLikelihood, offset: float) -> float:
    """``-2 log`` likelihood ratio of ``offset`` against the curve's peak (the curve's worst value outside)."""
    ll = lik.log_likelihood()
    ok = np.isfinite(ll)
    if not ok.any():
        return float("nan")
    x, y = lik.offsets[ok], ll[ok]
    if offset < x[0] or offset > x[-1]:
        return float(-2.0 * y.min())
    return float(-2.0 * np.interp(offset, x, y))


def time_statistic(lik: OffsetLikelihood, offset: float, sigma: float) -> float:
    """The frame's evidence against its clock being at ``offset`` (standard deviation ``sigma``): the innovation's
    NIS, the refined peak against ``offset`` with both variances, bounded by the curve's likelihood ratio
    (:func:`glr_at`). Near the peak the refined match speaks: the grid curve's own minimum can lie a sigma or more
    from it (rooftop dev seed 202: 9.5 ms, with sigma 6.2 ms), and its GLR then accuses a clock the refined match
    agrees with. Far from it the curve does: a flat or ambiguous curve cannot accuse, however narrow its peak."""
    nis = (float(lik.offset) - offset) ** 2 / (float(lik.sigma) ** 2 + sigma**2)
    return float(min(nis, glr_at(lik, offset)))


def time_evidence(
    stamps: np.ndarray,
    liks: list[OffsetLikelihood],
    seed: tuple[float, float, float] | None,
    cfg: IntegrityConfig,
    clock: ClockConfig | None = None,
) -> TimeEvidence:
    """Run the tracker over the frames; ``seed`` = (offset, sigma, drift) from the smoother, if any."""
    # matches are judged by their own sigmas: a scale learnt from accepted matches is one an attacker could grow
    clock = (clock or ClockConfig()).replace(max_step_s=cfg.max_clock_step_s, max_innovation_s=cfg.max_innovation_s,
                                             rescale_matches=False)
    tracker = ClockTracker(clock)
    if seed is not None and all(np.isfinite(seed)):
        tracker.seed(*seed)
    K = len(stamps)
    pred, psig, glr, meas = (np.full(K, np.nan) for _ in range(4))
    acc = np.zeros(K, bool)
    run: list[int] = []  # frames rejected since the last accepted match
    for k, (s, lk) in enumerate(zip(stamps, liks, strict=True)):
        p = tracker.predict(float(s))
        pred[k], psig[k] = p.offset, p.sigma
        if lk is None or not lk.informative or not np.isfinite(lk.offset) or not np.isfinite(lk.sigma):
            tracker.miss(widen=lk is not None and lk.on_edge)
            continue
        meas[k] = lk.offset
        if tracker.n_matches > 0:
            glr[k] = time_statistic(lk, p.offset, p.sigma)
        g = tracker.gate(float(lk.offset), float(lk.sigma))
        acc[k] = g.accepted
        if g.explained:  # a clock step the stamps account for: its run is measured against the clock it is on
            run = run[-(clock.reinit_after - 1):] if clock.reinit_after > 1 else []  # the rest of the consistent run
            for j in run:
                glr[j] = time_statistic(liks[j], tracker.bias - tracker.drift * (float(s) - float(stamps[j])),
                                        tracker.sigma)
            acc[run] = True
        run = [] if g.accepted else [*run, k]
    return TimeEvidence(pred, psig, glr, meas, acc)


def pose_time_residuals(poses, estimates, nav) -> np.ndarray:
    """Per frame: the squared horizontal distance (m^2) between where the frame's *content* puts the GNSS
    antenna (its G-ICP pose against the map, with the lever arm) and where the GNSS track has it at the
    frame's estimated time. Delaying or replaying a moving rig's frames moves the first by speed x delay;
    NaN without GNSS at that time or a registration."""
    out = np.full(len(poses), np.nan)
    track = getattr(nav, "track", None)
    if track is None:
        return out
    lever = np.append(nav.lever_arm_sensor, 1.0)
    for k, (pose, est) in enumerate(zip(poses, estimates, strict=True)):
        t = est.t_est
        if pose is None or not pose.result.ok or not np.isfinite(t) or not track.covers(t):
            continue
        d = (pose.T_map_sensor @ lever)[:2] - track.position(t)[:2]
        out[k] = float(d @ d)
    return out


@dataclass
class TimeCalibration:
    glr: ScaledChi2Null
    pose_time: ScaledChi2Null | None
    cusum_sim: np.ndarray  # sorted simulated clean CUSUM values (per frame)
    cusum_cap: float = np.inf  # the CUSUM is held below this (k above the clean 1e-3 quantile)
    block_frames: float = 1.0  # the bootstrap's mean block (frames), from the clean evidence's correlation

    def cusum_p(self, s: float) -> float:
        n = len(self.cusum_sim)
        if n == 0 or not np.isfinite(s):
            return float("nan")
        above = n - np.searchsorted(self.cusum_sim, s, side="left")
        return float((above + 1) / (n + 1))

    def cusum_threshold(self, alpha: float) -> float:
        """The clean ``1 - alpha`` quantile (numpy's linear rule), read off the sorted sample: np.quantile
        partitions all of it on every call: 8 of the 12 s of the seven 3,000-frame time-test runs of a unit test."""
        sim, n = self.cusum_sim, len(self.cusum_sim)
        if n == 0:
            return float("nan")
        pos = (n - 1) * (1.0 - alpha)
        lo = int(np.floor(pos))
        hi = min(lo + 1, n - 1)
        return float(sim[lo] + (pos - lo) * (sim[hi] - sim[lo]))


def cusum(z: np.ndarray, k: np.ndarray | float, cap: float = np.inf) -> np.ndarray:
    """One-sided Page CUSUM of ``z`` (NaN counts as 0: no evidence) with allowance ``k`` (per frame or
    one value), held below ``cap`` so that the alarm ends within a few frames of the end of an attack."""
    zz = np.nan_to_num(z, nan=0.0)
    kk = np.broadcast_to(np.asarray(k, float), np.shape(z))
    if zz.dtype == np.float64:  # Python floats: the same IEEE double arithmetic, ~5x faster than numpy scalars
        zz, kk = zz.tolist(), kk.tolist()
    s, out = 0.0, np.zeros(len(z))
    for i, (v, a) in enumerate(zip(zz, kk, strict=True)):
        s = min(max(0.0, s + v - a), cap)
        out[i] = s
    return out


def combined(ev: TimeEvidence, cal: TimeCalibration) -> tuple[np.ndarray, np.ndarray]:
    """Per frame the calibrated chi-square evidence about its time and its dof: the time match's likelihood
    ratio (1 dof) plus the pose-time residual (2 dof, moving rigs with GNSS); (NaN, 0) without either."""
    g = ev.glr / cal.glr.scale
    z = np.where(np.isfinite(g), g, 0.0)
    dof = np.isfinite(g).astype(float)
    if ev.pose_time is not None and cal.pose_time is not None:
        q = ev.pose_time / cal.pose_time.scale
        z = z + np.where(np.isfinite(q), q, 0.0)
        dof = dof + 2.0 * np.isfinite(q)
    return np.where(dof > 0, z, np.nan), dof


def calibrate_time(ev: TimeEvidence, cfg: IntegrityConfig) -> TimeCalibration | None:
    """Scales of both sources (medians: robust to a minority of attacked frames) and the CUSUM's null by a
    stationary block bootstrap of the sequence's clean frames (those the fitted chi-square does not reject at
    ``trim_p``; the others count as frames without evidence), with the mean block chosen from the correlation of
    the clean evidence (:func:`~lidar_fg.integrity.stats.block_length`): clean clock errors persist over frames
    (rooftop dev seed 202: frames 16-19 all 20-33 ms off), and resampled frame by frame their runs looked like a
    sustained shift (AR(1) errors, phi 0.8, 40-frame sequences: 3.6 % of the frames flagged at alpha 0.01; in
    blocks 1.1 %)."""
    has_glr = np.isfinite(ev.glr).sum() >= 3
    has_pt = ev.pose_time is not None and np.isfinite(ev.pose_time).sum() >= 3
    if not (has_glr or has_pt):
        return None
    gnull = ScaledChi2Null.fit(ev.glr) if has_glr else ScaledChi2Null(1.0, 1.0, 0)
    pnull = ScaledChi2Null.fit(ev.pose_time, dof=2.0) if has_pt else None
    cal = TimeCalibration(gnull, pnull, np.zeros(0))
    z, dof = combined(ev, cal)
    ok = dof > 0
    clean = ok & (chi2.sf(np.nan_to_num(z, nan=np.inf), np.maximum(dof, 1)) > cfg.trim_p)
    rng = np.random.default_rng(cfg.seed)
    if clean.sum() >= 3:
        x = np.where(clean, z, np.nan)  # frames without time evidence (NaN) decay the CUSUM
        cal.block_frames = block_length(x)
        n = int(cfg.cusum_sim_frames / max(clean.mean(), 0.05))  # about cusum_sim_frames with evidence
        pick = stationary_bootstrap(len(x), n, cal.block_frames, rng)
        evid = np.isfinite(x[pick])
        ks = cfg.cusum_k * np.where(evid, np.maximum(dof[pick], 1.0), 1.0)
        cal.cusum_sim = np.sort(cusum(x[pick], ks)[evid])  # the CUSUM is tested at frames with evidence only
        cal.cusum_cap = float(np.quantile(cal.cusum_sim, 1 - 1e-3) + cfg.cusum_k)
    return cal


def time_tests(
    ev: TimeEvidence, cal: TimeCalibration, cfg: IntegrityConfig
) -> tuple[list[TestResult], list[TestResult]]:
    """Per frame ``time_nis`` (the combined chi-square) and ``time_cusum`` results (p-values; levels are
    set by the verdict)."""
    z, dof = combined(ev, cal)
    has = dof > 0
    # one call per array, not per frame (a scalar call into scipy.stats costs ~0.1 ms): the same values
    p_all, thr_all = np.full(len(z), np.nan), np.full(len(z), np.nan)
    if has.any():
        p_all[has], thr_all[has] = chi2.sf(z[has], dof[has]), chi2.isf(cfg.alpha, dof[has])
    nis = []
    for v, d, h, p, thr in zip(z.tolist(), dof.tolist(), has.tolist(), p_all.tolist(), thr_all.tolist(), strict=True):
        if h:
            nis.append(TestResult("time_nis", v, d, p, cfg.alpha, thr, p <= cfg.alpha))
        else:
            nis.append(TestResult("time_nis", alpha=cfg.alpha))
    s = cusum(z, cfg.cusum_k * np.maximum(dof, 1.0), cal.cusum_cap)
    cus = []
    for k, v in enumerate(s):
        # a frame without time evidence of its own is not tested: the CUSUM there speaks of earlier frames
        if dof[k] <= 0 or len(cal.cusum_sim) == 0:
            cus.append(TestResult("time_cusum", alpha=cfg.alpha))
            continue
        p = cal.cusum_p(v)
        thr = cal.cusum_threshold(cfg.alpha)
        cus.append(TestResult("time_cusum", float(v), float("nan"), p, cfg.alpha, thr, p <= cfg.alpha))
    return nis, cus


def frame_digest(points: np.ndarray, min_points: int = 1) -> str | None:
    """A hash of the frame's valid points (finite, not at the origin); None for a frame with fewer than
    ``min_points`` of them (nothing to replay: two empty, all-NaN or all-zero frames are equal without anything
    being repeated)."""
    points = np.asarray(points)
    valid = points[np.isfinite(points).all(axis=1) & (np.abs(points).sum(axis=1) > 0)] if len(points) else points
    if len(valid) < min_points:
        return None
    return hashlib.blake2b(np.ascontiguousarray(valid).tobytes(), digest_size=16).hexdigest()


def duplicate_tests(digests: list[str | None], alpha: float) -> list[TestResult]:
    """``duplicate``: statistic 1 and p-value 0 when the frame repeats an earlier one byte for byte (not run
    on a frame without a digest)."""
    seen: set[str] = set()
    out = []
    for d in digests:
        if d is None:
            out.append(TestResult("duplicate", alpha=alpha))
            continue
        dup = d in seen
        seen.add(d)
        out.append(TestResult("duplicate", float(dup), float("nan"), 0.0 if dup else 1.0, alpha, 0.5, dup))
    return out
