"""One sweep of one scanner: rays posed at their own times, cast against static + moving actors.

The static scene is cast once for all rays of the sweep (per-ray origins and directions, so a moving
scanner's motion during the sweep is exact). Actors are culled per sweep with a swept bounding sphere,
then only the rays that can reach an actor before the static hit are cast in the actor's part frames,
each at its own time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.sim.actors import Actor
from lidar_fg.sim.scanners import ScannerModel
from lidar_fg.sim.scene import StaticScene


@dataclass
class SweepResult:
    """Kept returns of a sweep: sensor-frame points, per-point times from the sweep start, labels."""

    points: np.ndarray
    t: np.ndarray
    intensity: np.ndarray
    label: np.ndarray
    n_rays: int


def cast_sweep(static: StaticScene, actors: list[Actor], scanner: ScannerModel, rng: np.random.Generator,
               T_local_sensor, tau_start: float, scan_time: float, exclude: int | None = None) -> SweepResult:
    """Simulate the sweep starting at ``tau_start`` (s since simulation start, true time).

    ``T_local_sensor`` is a (4, 4) fixed pose or a callable ``tau (N,) -> (N, 4, 4)``; ``scan_time`` is the
    scanner's own running time (pattern phase); ``exclude`` an actor id not seen (the rig carrying it).
    """
    pat = scanner.rays(scan_time)
    tau = tau_start + pat.t
    if callable(T_local_sensor):
        T = _interpolated_poses(T_local_sensor, tau)
        origins = T[:, :3, 3]
        dirs = np.einsum("nij,nj->ni", T[:, :3, :3], pat.dirs)
    else:
        T = np.asarray(T_local_sensor)
        origins = np.broadcast_to(T[:3, 3], pat.dirs.shape)
        dirs = pat.dirs @ T[:3, :3].T
    t_hit, cos_inc, refl = static.cast(origins, dirs)
    label = np.zeros(len(dirs), np.int32)
    _cast_actors(actors, origins, dirs, tau, t_hit, cos_inc, refl, label, scanner.cfg.max_range, exclude)
    keep, r, inten = scanner.returns(rng, t_hit, cos_inc, refl)
    pts = pat.dirs[keep] * r[keep, None]
    return SweepResult(pts, pat.t[keep], inten[keep], label[keep], len(dirs))


def _interpolated_poses(T_at, tau: np.ndarray, step: float = 2e-4) -> np.ndarray:
    """T_at(tau) for many rays from samples every ``step`` s (linear; errors ~1e-9 for smooth motion)."""
    t0, t1 = float(tau.min()), float(tau.max())
    n = max(2, int(np.ceil((t1 - t0) / step)) + 1)
    grid = np.linspace(t0, t1, n)
    Tg = T_at(grid)
    out = np.zeros((len(tau), 4, 4))
    out[:, 3, 3] = 1.0
    for r in range(3):
        for c in range(4):
            out[:, r, c] = np.interp(tau, grid, Tg[:, r, c])
    return out


def _cast_actors(actors: list[Actor], origins: np.ndarray, dirs: np.ndarray, tau: np.ndarray, t_hit: np.ndarray,
                 cos_inc: np.ndarray, refl: np.ndarray, label: np.ndarray, max_range: float,
                 exclude: int | None) -> None:
    """Update (t_hit, cos_inc, refl, label) in place where an actor is hit before the static scene."""
    o_mid = origins.mean(axis=0)
    spread = float(np.sqrt(((origins - o_mid) ** 2).sum(1).max()))
    t0, t1 = float(tau.min()), float(tau.max())
    cands = []
    for a in actors:
        if a.id == exclude:
            continue
        c, r, vis = a.bound(t0, t1)
        r += spread
        w = c - o_mid
        dist = float(np.linalg.norm(w))
        if vis and dist - r < max_range:
            cands.append((a, w, r, dist))
    if not cands:
        return
    U = np.stack([w / max(d, 1e-9) for _, w, _, d in cands], 1)  # (3, A) unit directions to the centres
    R = np.array([r for _, _, r, _ in cands])
    D = np.array([d for _, _, _, d in cands])
    # a ray can touch sphere j iff its angle to the centre is below asin(R/D) (always, when inside)
    cos_thr = np.where(R < D, np.sqrt(np.maximum(1 - (R / np.maximum(D, 1e-9)) ** 2, 0.0)), -2.0)
    hit = (dirs @ U) > cos_thr[None]
    for j in np.flatnonzero(hit.any(axis=0)):
        idx = np.flatnonzero(hit[:, j])
        a, _, r, d = cands[j]
        idx = idx[d - r < np.minimum(t_hit[idx], max_range)]  # occluded by a nearer static hit
        if not len(idx):
            continue
        t, c, rf = a.cast(origins[idx], dirs[idx], tau[idx])
        m = t < t_hit[idx]
        sel = idx[m]
        t_hit[sel], cos_inc[sel], refl[sel], label[sel] = t[m], c[m], rf[m], a.id
