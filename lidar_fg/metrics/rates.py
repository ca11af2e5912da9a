"""Rates with intervals, ROC and the frame score: the one definition of each, used by ``eval``, the report and
the benchmarks (``docs/design.md``, section "Metrics").

Definitions:

* a frame's **score** is ``-log10(p)`` of its family-wise p-value (p clipped to 1e-300); a frame without a
  p-value (no test ran: ``unverifiable``) scores -1, below every frame that was tested;
* the **false-alarm rate** is the share of clean frames (truth ``none``) with a verdict that were flagged
  ``spoofed``: ``unverifiable`` clean frames made no claim and are left out of numerator and denominator;
* the **detection rate** of an attack is the share of its frames flagged ``spoofed`` (an ``unverifiable``
  attacked frame counts as missed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

FALSE_ALARM_LEVELS = (0.001, 0.01, 0.05, 0.1, 0.2)

@dataclass(frozen=True)
class Rate:
    """``k`` successes out of ``n`` with the Wilson score interval ``[low, high]`` at ``confidence``."""

    k: int
    n: int
    rate: float
    low: float
    high: float
    confidence: float = 0.95

    def __str__(self) -> str:
        if self.n == 0:
            return "0/0 (no frames)"
        return f"{self.k}/{self.n} = {100 * self.rate:.1f}% [{100 * self.low:.1f}, {100 * self.high:.1f}]%"


def rate_with_ci(k: int, n: int, confidence: float = 0.95) -> Rate:
    """Binomial proportion ``k / n`` with its Wilson score interval (good at k = 0 and small n).

    ``n == 0`` gives rate NaN and the uninformative interval [0, 1].
    """
    k, n = int(k), int(n)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return Rate(0, 0, math.nan, 0.0, 1.0, confidence)
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return Rate(k, n, p, low, high, confidence)


def roc_curve(scores: Sequence[float], labels: Sequence[bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC of "flag when score >= threshold": ``(fpr, tpr, thresholds)``, from (0, 0) to (1, 1).

    Tied scores form one step (a diagonal segment when the tie mixes classes). ``thresholds[0]`` is +inf.
    NaN scores are not allowed (map them to a low score first). Raises ValueError without both classes.
    """
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores and labels differ in length ({s.size} vs {y.size})")
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"ROC needs positives and negatives (got {n_pos} positive, {n_neg} negative)")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last_of_tie = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]
    tp = np.cumsum(y)[last_of_tie]
    fp = (last_of_tie + 1) - tp
    fpr = np.r_[0.0, fp / n_neg]
    tpr = np.r_[0.0, tp / n_pos]
    return fpr, tpr, np.r_[np.inf, s[last_of_tie]]


def auc(fpr: Sequence[float], tpr: Sequence[float]) -> float:
    """Area under a curve given by points sorted by ``fpr`` (trapezoid rule)."""
    x = np.asarray(fpr, dtype=float)
    y = np.asarray(tpr, dtype=float)
    if x.shape != y.shape or x.size < 2:
        raise ValueError("auc needs two equal-length arrays of at least 2 points")
    if np.any(np.diff(x) < 0):
        raise ValueError("fpr must be non-decreasing")
    return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))


def roc_auc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """AUC of :func:`roc_curve` (= P(score_pos > score_neg) + P(tie) / 2)."""
    return auc(*roc_curve(scores, labels)[:2])


def frame_scores(p_values: Sequence[float]) -> np.ndarray:
    """ROC score of a frame: ``-log10(p)`` (p clipped to 1e-300); frames without a p-value score -1."""
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, -1.0)
    ok = np.isfinite(p)
    out[ok] = -np.log10(np.clip(p[ok], 1e-300, 1.0))
    return out


def false_alarms(verdict: Sequence[str], clean: Sequence[bool]) -> Rate:
    """False alarms among the clean frames that got a verdict (``unverifiable`` ones left out)."""
    v = np.asarray(verdict, dtype=object)
    c = np.asarray(clean, dtype=bool) & (v != "unverifiable")
    return rate_with_ci(int(((v == "spoofed") & c).sum()), int(c.sum()))


def false_alarm_rate_at(p_values: Sequence[float], verdict: Sequence[str], clean: Sequence[bool],
                        levels: Sequence[float] = FALSE_ALARM_LEVELS) -> dict[str, float]:
    """Calibration: per level, the share of the clean frames with a verdict whose p-value is at or below it."""
    p = np.asarray(p_values, dtype=float)
    c = np.asarray(clean, dtype=bool) & (np.asarray(verdict, dtype=object) != "unverifiable")
    return {str(a): float(np.mean(p[c] <= a)) if c.any() else float("nan") for a in levels}


def detections(verdict: Sequence[str], positives: Sequence[bool]) -> Rate:
    """Frames flagged ``spoofed`` among the attacked frames ``positives``."""
    v = np.asarray(verdict, dtype=object)
    pos = np.asarray(positives, dtype=bool)
    return rate_with_ci(int(((v == "spoofed") & pos).sum()), int(pos.sum()))


def detection_auc(scores: Sequence[float], positives: Sequence[bool], clean: Sequence[bool]) -> float:
    """AUC of the frame scores of the attacked frames against the clean frames (NaN without both)."""
    s = np.asarray(scores, dtype=float)
    pos = np.asarray(positives, dtype=bool)
    neg = np.asarray(clean, dtype=bool) & ~pos
    if not pos.any() or not neg.any():
        return float("nan")
    return roc_auc(np.r_[s[pos], s[neg]], np.r_[np.ones(int(pos.sum()), bool), np.zeros(int(neg.sum()), bool)])
