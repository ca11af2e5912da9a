"""Point helpers shared by the attack kinds: per-point fields for new points, range re-jitter, ray/box hits,
the ground height under a position (see ``docs/attacks.md``)."""

from __future__ import annotations

import numpy as np

from lidar_fg.types import Frame

#: the ground height near a position is this percentile of the z of the points there
GROUND_PERCENTILE = 10.0


def sample_fields(like: Frame, n: int, rng: np.random.Generator, period: float
                  ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, np.ndarray]]:
    """Per-point fields for ``n`` new points of frame ``like``: t uniform over its t range, intensity and
    extra fields drawn from its own values (zeros when the frame is empty)."""
    t = inten = None
    if like.t is not None:
        lo, hi = (float(like.t.min()), float(like.t.max())) if len(like) else (0.0, period)
        t = rng.uniform(lo, hi, n)
    if like.intensity is not None:
        inten = rng.choice(like.intensity, n) if len(like) else np.zeros(n, np.float32)
    extra = {}
    rows = rng.integers(0, len(like), n) if len(like) else None
    for k, v in like.extra.items():
        extra[k] = v[rows] if rows is not None else np.zeros((n, *v.shape[1:]), v.dtype)
    return t, inten, extra


def append_points(frame: Frame, pts: np.ndarray, rng: np.random.Generator, period: float) -> Frame:
    """``frame`` with the points ``pts`` (sensor frame) appended, their fields from :func:`sample_fields`."""
    t, inten, extra = sample_fields(frame, len(pts), rng, period)
    return Frame(np.concatenate([frame.points, pts]), frame.stamp_ns, frame.scanner,
                 t=None if t is None else np.concatenate([frame.t, t]),
                 intensity=None if inten is None else np.concatenate([frame.intensity, inten]),
                 extra={k: np.concatenate([v, extra[k]]) for k, v in frame.extra.items()}, index=frame.index)


def conform(new: Frame, like: Frame, rng: np.random.Generator, period: float) -> Frame:
    """``new``'s points with exactly ``like``'s per-point fields (kept from ``new`` where it has them)."""
    n = len(new)
    t, inten, extra = sample_fields(like, n, rng, period)
    if like.t is not None and new.t is not None:
        t = new.t
    if like.intensity is not None and new.intensity is not None:
        inten = new.intensity
    for k, v in like.extra.items():
        w = new.extra.get(k)
        if w is not None and w.shape[1:] == v.shape[1:]:
            extra[k] = w.astype(v.dtype)
    return Frame(new.points, like.stamp_ns, like.scanner, t=t, intensity=inten, extra=extra, index=like.index)


def renoise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Points re-measured along their own rays: range + N(0, sigma^2)."""
    if sigma <= 0 or not len(points):
        return points.copy()
    r = np.linalg.norm(points, axis=1)
    s = np.ones(len(points))
    ok = r > 0
    s[ok] = np.maximum(r[ok] + rng.normal(0.0, sigma, int(ok.sum())), 1e-3) / r[ok]
    return points * s[:, None]


def box_hits(points: np.ndarray, T_sensor_box: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
    """Rays from the sensor origin through ``points`` that enter the box before their real return:
    indices and entry ranges."""
    if not len(points):
        return np.zeros(0, np.int64), np.zeros(0)
    r = np.linalg.norm(points, axis=1)
    ok = r > 0
    u = np.zeros_like(points)
    u[ok] = points[ok] / r[ok, None]
    R, c = T_sensor_box[:3, :3], T_sensor_box[:3, 3]
    o = -c @ R  # sensor origin in the box frame
    d = u @ R
    half = 0.5 * np.asarray(size, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    hi = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
    par = d == 0  # parallel to a slab: inside it or never
    inside = np.abs(o) <= half
    lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
    tn, tf = lo.max(1), hi.min(1)
    hit = ok & (tn <= tf) & (tn > 0) & (tn < r)
    idx = np.flatnonzero(hit)
    return idx, tn[idx]


def percentile_ground(z: np.ndarray) -> float:
    """Ground height from the z of the points near a position (:data:`GROUND_PERCENTILE`)."""
    return float(np.percentile(z, GROUND_PERCENTILE))
