"""Clock models. The reference runs on GNSS time (offset 0); the target on a free or NTP clock.

Target clock reading at true (reference) time ``t``: ``c(t) = t - offset(t)`` with
``offset(t) = offset0 + drift * (t - t_begin) + sum of NTP steps before t``. A target frame whose sweep
starts at true time ``t_k`` is stamped ``s_k = c(t_k) + e_k`` (stamping jitter ``e_k ~ N(0, jitter^2)``),
so ``offset_true = t_k - s_k = offset(t_k) - e_k``. The target's oscillator sets its sweep period:
successive sweeps start ``period / (1 - drift)`` apart in true time, at a phase independent of the
reference's sweeps. NTP steps jump the clock reading, not the sweeps. Dropped frames are sweeps that are
never written (the frame index counts written frames only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.config import Config


@dataclass
class ClockConfig(Config):
    """Target clock model; each range (lo, hi) is drawn uniformly per dataset from the seed.

    ``offset_s``: initial offset range; ``drift_ppm``: drift range; ``jitter_ms``: range of the stamping
    jitter sigma; NTP steps arrive at ``ntp_step_rate_hz`` (Poisson) with size ~ N(0, ``ntp_step_sigma_s``)
    clipped to +/- ``ntp_step_max_s`` (keeps frame stamps increasing); ``steps`` adds steps of its own, each
    (seconds after the recording's start, size in s), as a fault scenario needs (a size above the target's
    period makes the stamps go backwards, which the dataset loader rejects);
    each target sweep is dropped with probability ``drop_rate``.
    """

    offset_s: tuple[float, float] = (-0.5, 0.5)
    drift_ppm: tuple[float, float] = (-50.0, 50.0)
    jitter_ms: tuple[float, float] = (1.0, 3.0)
    ntp_step_rate_hz: float = 0.005
    ntp_step_sigma_s: float = 0.03
    ntp_step_max_s: float = 0.08
    drop_rate: float = 0.01
    steps: tuple[tuple[float, float], ...] = ()


@dataclass
class TargetClock:
    """A drawn clock: ``steps`` is a list of (true time, size) with ``offset`` growing by ``size`` after it."""

    t_begin: float
    offset0: float
    drift: float
    jitter: float
    steps: list[tuple[float, float]]

    @classmethod
    def draw(cls, cfg: ClockConfig, rng: np.random.Generator, t_begin: float, duration: float) -> TargetClock:
        offset0 = float(rng.uniform(*cfg.offset_s))
        drift = float(rng.uniform(*cfg.drift_ppm)) * 1e-6
        jitter = float(rng.uniform(*cfg.jitter_ms)) * 1e-3
        n = int(rng.poisson(cfg.ntp_step_rate_hz * duration)) if cfg.ntp_step_rate_hz > 0 else 0
        times = np.sort(rng.uniform(t_begin, t_begin + duration, n))
        sizes = np.clip(rng.normal(0.0, cfg.ntp_step_sigma_s, n), -cfg.ntp_step_max_s, cfg.ntp_step_max_s)
        steps = [(float(t), float(s)) for t, s in zip(times, sizes, strict=True)]
        steps += [(t_begin + float(dt), float(size)) for dt, size in cfg.steps]  # after the draws: seeds unchanged
        steps.sort()
        return cls(t_begin, offset0, drift, jitter, steps)

    def offset(self, t: np.ndarray | float) -> np.ndarray:
        """offset(t) = true time - clock reading, without stamping jitter."""
        t = np.asarray(t, dtype=np.float64)
        off = self.offset0 + self.drift * (t - self.t_begin)
        for ts, size in self.steps:
            off = off + np.where(t >= ts, size, 0.0)
        return off

    def reading(self, t: np.ndarray | float) -> np.ndarray:
        """The target clock's reading at true time ``t``."""
        return np.asarray(t, dtype=np.float64) - self.offset(t)

    def to_dict(self) -> dict:
        return {"t_begin": self.t_begin, "offset0": self.offset0, "drift": self.drift, "jitter_sigma": self.jitter,
                "steps": [{"t": t, "size": s} for t, s in self.steps],
                "model": "offset(t) = offset0 + drift*(t - t_begin) + sum(steps with t_step <= t); "
                         "offset_true = offset(t_true) - jitter_k"}


def sweep_times(t_first: float, n: int, period: float, drift: float = 0.0) -> np.ndarray:
    """True start times of ``n`` sweeps of a scanner whose oscillator runs ``drift`` fast or slow."""
    return t_first + np.arange(n) * (period / (1.0 - drift))


def to_ns(stamp_s: np.ndarray) -> np.ndarray:
    """Seconds -> integer nanoseconds (exact for the magnitudes used: int64 arithmetic after rounding)."""
    return np.round(np.asarray(stamp_s, dtype=np.float64) * 1e9).astype(np.int64)
