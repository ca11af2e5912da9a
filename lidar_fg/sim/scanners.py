"""Scanner models: emission patterns (ray directions + per-ray times) and the return model.

Sensor frame: x forward, y left, z up. A frame ("sweep") lasts one period (100 ms at 10 Hz); per-ray
times ``t`` are seconds from the first ray of the sweep, which is the instant the frame stamp marks.

* ``vlp32c``: spinning, 32 lasers with the VLP-32C's non-uniform elevation table (-25..+15 deg) and its
  per-laser azimuth offsets (approximate), 1800 azimuth steps per sweep (0.2 deg), lasers fired in 16
  pairs 2.304 us apart; 57,600 rays per sweep in firing (column, laser) order.
* ``avia``: Livox Avia-like non-repetitive rosette (two counter-rotating prisms, 6 beams), 70.4 x 77.2 deg,
  240,000 rays/s = 24,000 per frame; the pattern phase runs on across frames, so coverage differs.
* ``horizon``: Livox Horizon-like Lissajous sweep (6 beams stacked vertically), 81.7 x 25.1 deg, 24,000 per
  frame.
* ``vlp16``: spinning, 16 lasers -15..+15 deg every 2 deg (interleaved firing order), fired one at a time
  2.304 us apart while the head turns; 1800 columns per sweep at 10 Hz (0.2 deg), 28,800 rays.
* ``os1_64``: Ouster OS1-64-like spinning, 64 lasers uniformly over -22.5..+22.5 deg fired together with a
  4-way staggered azimuth offset, 1024 columns per sweep at any rate (the 1024x10 and 1024x20 modes), 65,536 rays.

Spinning models run at ``rate_hz`` 10 or 20: a Velodyne fires at a fixed rate, so its columns per sweep scale
with ``10 / rate_hz`` (900 at 20 Hz); the Ouster keeps 1024.

Return model: a return is possible within [min_range, max_range]; its detection probability is
``(1 - dropout) * (1 - exp(-(rho cos(inc) / r^2) / E0))`` with ``E0`` set so that an 80 % reflective
target at normal incidence is detected with probability 1/2 at ``range_80`` (grazing ground and dark
surfaces fade first); range noise is Gaussian with ``range_sigma``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.config import Config
from lidar_fg.errors import ConfigError

# VLP-32C vertical angles by laser id (deg), from the sensor manual; lasers fire in pairs (0,1), (2,3), ...
VLP32C_ELEVATION_DEG = np.array([
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333,
    0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0, 7.0, 4.667, -2.333, -2.0,
    15.0, 10.333, -1.333,
])
# Approximate per-laser azimuth offsets (deg) of the VLP-32C calibration.
VLP32C_AZIMUTH_OFFSET_DEG = np.array([
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4,
    -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
])
VLP32C_PAIR_DT = 2.304e-6
# VLP-16 vertical angles by laser id (deg), interleaved as the lasers fire: -15, 1, -13, 3, ..., -1, 15
VLP16_ELEVATION_DEG = np.array([-15.0 + 16.0 * (k % 2) + 2.0 * (k // 2) for k in range(16)])
VLP16_FIRING_DT = 2.304e-6
# OS1-64: 64 lasers from the top down, uniformly over +22.5..-22.5 deg; approximate staggered azimuth offsets
OS1_64_ELEVATION_DEG = np.linspace(22.5, -22.5, 64)
OS1_64_AZIMUTH_OFFSET_DEG = np.tile([3.164, 1.055, -1.055, -3.164], 16)

MODELS = ("vlp32c", "avia", "horizon", "vlp16", "os1_64")
MODEL_NAMES = {"vlp32c": "Velodyne VLP-32C (simulated)", "avia": "Livox Avia (simulated)",
               "horizon": "Livox Horizon (simulated)", "vlp16": "Velodyne VLP-16 (simulated)",
               "os1_64": "Ouster OS1-64 (simulated)"}


@dataclass
class ScannerConfig(Config):
    """One scanner's model and return model. ``range_80``: range (m) of 50 % detection at 80 % reflectivity."""

    model: str = "avia"
    rate_hz: float = 10.0
    range_sigma: float = 0.02
    min_range: float = 1.0
    max_range: float = 200.0
    range_80: float = 190.0
    dropout: float = 0.02
    intensity_sigma: float = 0.03

    choices = {"model": MODELS}


def default_scanner(model: str) -> ScannerConfig:
    if model == "vlp32c":
        return ScannerConfig(model="vlp32c", range_sigma=0.03, min_range=0.5, max_range=200.0, range_80=160.0,
                             dropout=0.03)
    if model == "avia":
        return ScannerConfig(model="avia", range_sigma=0.02, min_range=1.0, max_range=320.0, range_80=190.0)
    if model == "horizon":
        return ScannerConfig(model="horizon", range_sigma=0.02, min_range=0.5, max_range=260.0, range_80=160.0)
    if model == "vlp16":
        return ScannerConfig(model="vlp16", range_sigma=0.03, min_range=0.5, max_range=100.0, range_80=90.0,
                             dropout=0.03)
    if model == "os1_64":
        return ScannerConfig(model="os1_64", range_sigma=0.03, min_range=0.3, max_range=120.0, range_80=100.0)
    raise ConfigError(f"unknown scanner model {model!r} (known: {', '.join(MODELS)})")


@dataclass
class RayPattern:
    """Rays of one sweep: unit directions (N, 3) in the sensor frame and times (N,) from the sweep start."""

    dirs: np.ndarray
    t: np.ndarray
    channel: np.ndarray


def _dirs_from_angles(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], 1)


class ScannerModel:
    """Emission pattern + return model of one scanner."""

    pattern: str = "non_repetitive"

    def __init__(self, cfg: ScannerConfig, phase: float = 0.0):
        self.cfg = cfg
        self.period = 1.0 / cfg.rate_hz
        self.phase = phase  # pattern phase at power-on (s), seeded
        self.e0 = 0.8 / cfg.range_80**2 / np.log(2.0)

    @property
    def name(self) -> str:
        return self.cfg.model

    def rays(self, scan_time: float) -> RayPattern:  # pragma: no cover - abstract
        raise NotImplementedError

    def returns(self, rng: np.random.Generator, r: np.ndarray, cos_inc: np.ndarray, refl: np.ndarray):
        """(keep mask, noisy range, intensity 0..255) for true hit distances ``r`` (inf = no hit)."""
        c = self.cfg
        ok = np.isfinite(r) & (r >= c.min_range) & (r <= c.max_range)
        rr = np.where(ok, r, 1.0)
        energy = refl * np.maximum(cos_inc, 0.0) / np.maximum(rr, 1.0) ** 2
        p = (1.0 - c.dropout) * (1.0 - np.exp(-energy / self.e0))
        keep = ok & (rng.random(len(r)) < p)
        noisy = rr + rng.normal(0.0, c.range_sigma, len(r))
        inten = np.clip(255 * refl * (0.3 + 0.7 * cos_inc) + rng.normal(0, 255 * c.intensity_sigma, len(r)), 0, 255)
        return keep, noisy, inten.astype(np.float32)


@dataclass(frozen=True)
class SpinningHead:
    """The laser head of a spinning model: per laser (in firing order) its elevation and azimuth offset (deg);
    lasers fire ``group`` at a time, groups ``group_dt`` s apart; ``columns_10hz`` columns per turn at 10 Hz,
    scaled by ``10 / rate_hz`` when ``fixed_firing_rate`` (Velodyne) and kept otherwise (Ouster);
    ``turn_while_firing``: a laser's azimuth follows the head's rotation to its own firing time."""

    elevation_deg: np.ndarray
    azimuth_offset_deg: np.ndarray
    columns_10hz: int
    group: int
    group_dt: float
    fixed_firing_rate: bool = True
    turn_while_firing: bool = False

    @property
    def n_lasers(self) -> int:
        return len(self.elevation_deg)

    def columns(self, rate_hz: float) -> int:
        return int(round(self.columns_10hz * 10.0 / rate_hz)) if self.fixed_firing_rate else self.columns_10hz


SPINNING_HEADS = {
    "vlp32c": SpinningHead(VLP32C_ELEVATION_DEG, VLP32C_AZIMUTH_OFFSET_DEG, 1800, 2, VLP32C_PAIR_DT),
    "vlp16": SpinningHead(VLP16_ELEVATION_DEG, np.zeros(16), 1800, 1, VLP16_FIRING_DT, turn_while_firing=True),
    "os1_64": SpinningHead(OS1_64_ELEVATION_DEG, OS1_64_AZIMUTH_OFFSET_DEG, 1024, 64, 0.0, fixed_firing_rate=False),
}
SPINNING_MODELS = tuple(SPINNING_HEADS)


class SpinningScanner(ScannerModel):
    """Spinning multi-laser scanner (VLP-32C, VLP-16, OS1-64-like): columns x lasers per sweep, rotating
    clockwise seen from above, rays in firing (column, laser) order."""

    pattern = "spinning"

    def __init__(self, cfg: ScannerConfig, phase: float = 0.0, start_azimuth_deg: float = 180.0,
                 head: SpinningHead | None = None):
        super().__init__(cfg, phase)
        self.head = head if head is not None else SPINNING_HEADS[cfg.model]
        h, n = self.head, self.head.columns(cfg.rate_hz)
        self.n_columns = n
        col = np.repeat(np.arange(n), h.n_lasers)
        laser = np.tile(np.arange(h.n_lasers), n)
        az = np.radians(start_azimuth_deg - col * 360.0 / n + h.azimuth_offset_deg[laser])
        el = np.radians(h.elevation_deg[laser])
        dt_fire = (laser // h.group) * h.group_dt
        t = col * (self.period / n) + dt_fire
        if h.turn_while_firing:
            az = az - 2 * np.pi * dt_fire / self.period
        self._pattern = RayPattern(_dirs_from_angles(az, el), t, laser.astype(np.int16))

    def rays(self, scan_time: float) -> RayPattern:
        return self._pattern


class LivoxScanner(ScannerModel):
    """Livox-like non-repetitive scanner: 6 beams, 240 kHz; ``kind`` 'rosette' (Avia) or 'lissajous' (Horizon)."""

    n_beams = 6
    points_per_second = 240_000

    def __init__(self, cfg: ScannerConfig, phase: float = 0.0):
        super().__init__(cfg, phase)
        if cfg.model == "avia":
            self.half_fov = np.radians([70.4 / 2, 77.2 / 2])
            self.kind = "rosette"
            # prism rotation frequencies (Hz), counter-rotating: 24 petals per 100 ms, successive petals
            # advance by a golden-ratio fraction of a turn, so the pattern never closes and coverage grows
            self.f1, self.f2 = 211.67, -28.33
            a = np.linspace(-1, 1, self.n_beams)
            self.beam_offset = np.stack([0.035 * a, 0.012 * np.sin(3 * a)], 1)
        else:
            self.half_fov = np.radians([81.7 / 2, 25.1 / 2])
            self.kind = "lissajous"
            self.f1, self.f2 = 87.31, 7.37  # horizontal, vertical oscillation (Hz)
            a = np.linspace(-1, 1, self.n_beams)  # each beam scans its own sixth of the vertical field
            self.beam_offset = np.stack([0.01 * a, a * (1 - 1 / self.n_beams)], 1)
        self.n_per_frame = int(round(self.points_per_second * self.period))
        k = np.arange(self.n_per_frame)
        self._t = k / self.points_per_second
        self._beam = (k % self.n_beams).astype(np.int16)

    def rays(self, scan_time: float) -> RayPattern:
        tau = scan_time + self.phase + self._t
        off = self.beam_offset[self._beam]
        if self.kind == "rosette":
            w1, w2 = 2 * np.pi * self.f1 * tau, 2 * np.pi * self.f2 * tau + 1.3
            u = 0.5 * (np.cos(w1) + np.cos(w2))
            v = 0.5 * (np.sin(w1) + np.sin(w2))
            s = 1.0 - np.abs(off).max()
            u, v = s * u + off[:, 0], s * v + off[:, 1]
        else:
            # fast horizontal sweeps; each beam oscillates slowly within its strip with a precessing phase,
            # so the sweep lines fall at different heights in every frame
            u = 0.99 * np.sin(2 * np.pi * self.f1 * tau) + off[:, 0]
            ph = 2 * np.pi * self.f2 * tau + 1.7 * self._beam + 0.6 * np.sin(2 * np.pi * 0.61 * tau)
            v = off[:, 1] + 1.05 / self.n_beams * np.sin(ph)
            v = np.clip(v, -1.0, 1.0)
        az, el = u * self.half_fov[0], v * self.half_fov[1]
        return RayPattern(_dirs_from_angles(az, el), self._t, self._beam)


def make_scanner(cfg: ScannerConfig, rng: np.random.Generator) -> ScannerModel:
    if cfg.model in SPINNING_HEADS:
        return SpinningScanner(cfg, phase=0.0, start_azimuth_deg=float(rng.uniform(0, 360)))
    if cfg.model in ("avia", "horizon"):
        return LivoxScanner(cfg, phase=float(rng.uniform(0, 1000.0)))
    raise ConfigError(f"unknown scanner model {cfg.model!r} (known: {', '.join(MODELS)})")
