"""Navigation sensors of a mobile target: RTK-GNSS (on GNSS time) and AHRS (stamped on the target clock).

GNSS fixes are the antenna position ``T_world_sensor(t) @ lever_arm`` at whole multiples of the GNSS
period, plus time-correlated (first-order Gauss-Markov) noise with the configured marginal sigmas.
AHRS samples are roll/pitch/yaw (deg, intrinsic Z-Y-X, yaw in the CRS grid frame) of ``T_world_sensor``
plus Gauss-Markov errors; their stamps are the target clock reading at the sample's true time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lidar_fg.config import Config
from lidar_fg.geometry import rpy_from_T
from lidar_fg.types import AhrsSeries, GnssSeries


@dataclass
class GnssConfig(Config):
    """RTK-GNSS: ``lever_arm`` is the antenna position in the sensor frame (m); ``latlon`` writes WGS84."""

    rate_hz: float = 10.0
    sigma_h: float = 0.02
    sigma_v: float = 0.04
    corr_time_s: float = 2.0
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.29)
    latlon: bool = False


@dataclass
class AhrsConfig(Config):
    """AHRS attitude errors (deg, marginal sigma) with correlation time ``corr_time_s``."""

    rate_hz: float = 50.0
    sigma_roll_pitch_deg: float = 0.3
    sigma_yaw_deg: float = 1.0
    corr_time_s: float = 5.0


def gauss_markov(rng: np.random.Generator, n: int, dt: float, tau: float, sigma: np.ndarray) -> np.ndarray:
    """(n, k) first-order Gauss-Markov noise with marginal std ``sigma`` (k,) and correlation time ``tau``."""
    sigma = np.atleast_1d(np.asarray(sigma, dtype=np.float64))
    a = np.exp(-dt / tau) if tau > 0 else 0.0
    w = rng.normal(size=(n, len(sigma))) * sigma * np.sqrt(1 - a * a)
    out = np.empty_like(w)
    out[0] = rng.normal(size=len(sigma)) * sigma
    for i in range(1, n):
        out[i] = a * out[i - 1] + w[i]
    return out


def simulate_gnss(cfg: GnssConfig, rng: np.random.Generator, T_world_sensor_at: Callable[[np.ndarray], np.ndarray],
                  t0: float, t1: float) -> tuple[GnssSeries, np.ndarray]:
    """Fixes on GNSS time within [t0, t1]; returns the series and the true antenna positions."""
    dt = 1.0 / cfg.rate_hz
    k0, k1 = int(np.ceil(t0 / dt)), int(np.floor(t1 / dt))
    t = np.arange(k0, k1 + 1) * dt
    T = T_world_sensor_at(t)
    truth = np.einsum("nij,j->ni", T[:, :3, :3], np.asarray(cfg.lever_arm, dtype=np.float64)) + T[:, :3, 3]
    noise = gauss_markov(rng, len(t), dt, cfg.corr_time_s, np.array([cfg.sigma_h, cfg.sigma_h, cfg.sigma_v]))
    return GnssSeries(t, truth + noise, np.full(len(t), cfg.sigma_h)), truth


def simulate_ahrs(cfg: AhrsConfig, rng: np.random.Generator, T_world_sensor_at: Callable[[np.ndarray], np.ndarray],
                  clock_reading: Callable[[np.ndarray], np.ndarray], t0: float, t1: float) -> AhrsSeries:
    """Attitude samples at true times in [t0, t1], stamped on the target clock (NTP steps included)."""
    dt = 1.0 / cfg.rate_hz
    t = t0 + np.arange(int(np.floor((t1 - t0) / dt)) + 1) * dt
    rpy = np.degrees(rpy_from_T(T_world_sensor_at(t)))
    sig = np.array([cfg.sigma_roll_pitch_deg, cfg.sigma_roll_pitch_deg, cfg.sigma_yaw_deg])
    rpy = rpy + gauss_markov(rng, len(t), dt, cfg.corr_time_s, sig)
    rpy[:, 2] = (rpy[:, 2] + 180.0) % 360.0 - 180.0
    stamp = clock_reading(t)
    keep = np.concatenate([[True], np.diff(stamp) > 0])  # a backward NTP step would repeat stamps: drop them
    keep &= np.maximum.accumulate(stamp) <= stamp
    return AhrsSeries(stamp[keep], rpy[keep], np.full(int(keep.sum()), cfg.sigma_yaw_deg))
