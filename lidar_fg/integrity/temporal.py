"""Time tampering: the offset track (Kalman, filterpy) against each frame's time-match likelihood.

A causal :class:`~lidar_fg.estimation.clock.ClockTracker` predicts each frame's offset from the past
matches and gates them; it accepts a consistent jump as a clock step only up to ``max_clock_step_s``,
so a replay or delay (a jump of the *content* time) keeps being measured against the true clock.

Per frame with an informative match, the generalised likelihood ratio of "the content is at the
predicted time" against the best time, ``glr = -2 log L(predicted) / L(peak)``, is chi-square(1)-like near
the peak and bounded by the curve's contrast far from it (a flat, ambiguous frame cannot accuse).
Its scale is calibrated on the sequence (heavy tails: wrong matches on clean frames are common).
``time_nis`` tests each frame; ``time_cusum`` accumulates ``glr - k`` (Page's CUSUM), with its threshold
and p-values from a Monte-Carlo of the calibrated clean distribution, so a sustained shift too small
for one frame is flagged within a few frames.

``duplicate`` flags a frame whose points are byte-identical to an earlier frame's (a frozen or replayed
buffer: a real sensor never measures the same cloud twice).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.integrity.config import IntegrityConfig
from lidar_fg.integrity.stats import ScaledChi2Null, TestResult
from lidar_fg.similarity import OffsetLikelihood


@dataclass
class TimeEvidence:
    predicted: np.ndarray  # (K,) offset predicted before each frame's match, s
    predicted_sigma: np.ndarray  # (K,)
    glr: np.ndarray  # (K,) NaN where the frame has no informative match
    measured: np.ndarray  # (K,) the match's peak, NaN where not informative
    accepted: np.ndarray  # (K,) bool: the tracker accepted the match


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


def time_evidence(
    stamps: np.ndarray,
    liks: list[OffsetLikelihood],
    seed: tuple[float, float, float] | None,
    cfg: IntegrityConfig,
    clock: ClockConfig | None = None,
) -> TimeEvidence:
    """Run the tracker over the frames; ``seed`` = (offset, sigma, drift) from the smoother, if any."""
    clock = (clock or ClockConfig()).replace(max_step_s=cfg.max_clock_step_s)
    tracker = ClockTracker(clock)
    if seed is not None and all(np.isfinite(seed)):
        tracker.seed(*seed)
    K = len(stamps)
    pred, psig, glr, meas = (np.full(K, np.nan) for _ in range(4))
    acc = np.zeros(K, bool)
    for k, (s, lk) in enumerate(zip(stamps, liks, strict=True)):
        p = tracker.predict(float(s))
        pred[k], psig[k] = p.offset, p.sigma
        if lk is None or not lk.informative or not np.isfinite(lk.offset) or not np.isfinite(lk.sigma):
            tracker.miss()
            continue
        meas[k] = lk.offset
        if tracker.n_matches > 0:
            glr[k] = glr_at(lk, p.offset)
        acc[k] = tracker.gate(float(lk.offset), float(lk.sigma)).accepted
    return TimeEvidence(pred, psig, glr, meas, acc)


@dataclass
class TimeCalibration:
    glr: ScaledChi2Null
    cusum_sim: np.ndarray  # sorted simulated clean CUSUM values (per frame)

    def cusum_p(self, s: float) -> float:
        n = len(self.cusum_sim)
        if n == 0 or not np.isfinite(s):
            return float("nan")
        above = n - np.searchsorted(self.cusum_sim, s, side="left")
        return float((above + 1) / (n + 1))

    def cusum_threshold(self, alpha: float) -> float:
        return float(np.quantile(self.cusum_sim, 1 - alpha)) if len(self.cusum_sim) else float("nan")


def cusum(z: np.ndarray, k: float) -> np.ndarray:
    """One-sided Page CUSUM of ``z`` (NaN counts as 0: no evidence) with allowance ``k``."""
    s, out = 0.0, np.zeros(len(z))
    for i, v in enumerate(np.nan_to_num(z, nan=0.0)):
        s = max(0.0, s + v - k)
        out[i] = s
    return out


def calibrate_time(ev: TimeEvidence, cfg: IntegrityConfig) -> TimeCalibration:
    null = ScaledChi2Null.fit(ev.glr)
    z = ev.glr / null.scale
    informative = np.isfinite(z)
    clean = (
        z[informative & (np.nan_to_num(z, nan=np.inf) < np.quantile(z[informative], 0.999))]
        if informative.any()
        else z[:0]
    )
    rng = np.random.default_rng(cfg.seed)
    sim = np.zeros(0)
    if len(clean) >= 3:
        frac = informative.mean()
        n = cfg.cusum_sim_frames
        draw = np.where(rng.random(n) < frac, rng.choice(clean, n), 0.0)
        sim = np.sort(cusum(draw, cfg.cusum_k))
    return TimeCalibration(null, sim)


def time_tests(
    ev: TimeEvidence, cal: TimeCalibration, cfg: IntegrityConfig
) -> tuple[list[TestResult], list[TestResult]]:
    """Per frame ``time_nis`` and ``time_cusum`` results (p-values; levels are set by the verdict)."""
    nis = [cal.glr.test("time_nis", g, cfg.alpha) for g in ev.glr]
    s = cusum(ev.glr / cal.glr.scale, cfg.cusum_k)
    any_match = np.cumsum(np.isfinite(ev.glr)) > 0
    cus = []
    for k, v in enumerate(s):
        if not any_match[k] or len(cal.cusum_sim) == 0:
            cus.append(TestResult("time_cusum", alpha=cfg.alpha))
            continue
        p = cal.cusum_p(v)
        cus.append(
            TestResult(
                "time_cusum", float(v), float("nan"), p, cfg.alpha, cal.cusum_threshold(cfg.alpha), p <= cfg.alpha
            )
        )
    return nis, cus


def frame_digest(points: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(points).tobytes(), digest_size=16).hexdigest()


def duplicate_tests(digests: list[str], alpha: float) -> list[TestResult]:
    """``duplicate``: statistic 1 and p-value 0 when the frame repeats an earlier one byte for byte."""
    seen: set[str] = set()
    out = []
    for d in digests:
        dup = d in seen
        seen.add(d)
        out.append(TestResult("duplicate", float(dup), float("nan"), 0.0 if dup else 1.0, alpha, 0.5, dup))
    return out
