"""Time refinement (stage d): the clock offset of one target frame from its moving points, each at its own time.

The similarity curve (:mod:`lidar_fg.guarantee.time_similarity`) grid-searches a truncated nearest-neighbour cost
and is the coarse initialiser and gate. This step refines its peak by Gauss-Newton on point-to-plane residuals
against the reference's moving surfaces predicted in continuous time (``docs/similarity.md``, time refinement):

    r_i(O) = n_j . (q_i + s(O) - p_j - v_j (stamp + dt_i + O - T_j)),     dr_i/dO = n_j . (s'(O) - v_j)

``q_i`` a dynamic target point (map frame) measured ``dt_i`` after the stamp, ``p_j`` its nearest reference moving
point (measured at ``T_j``, its track moving at ``v_j``), ``n_j`` the normal of the reference surface there, and
``s(O)`` the navigation placement of the frame (:class:`~lidar_fg.guarantee.position.Placement`). Only surfaces
both scanners see enter: the two normals, each oriented toward its own scanner, must agree (the back of a walker
seen by the target is not the front the reference sees: matched, that is the 0.1-0.3 s viewpoint bias), and the
pair must lie within ``max_distance_m``. The sigma comes from the residuals: their robust scale over the
independent surface patches matched (``patch_m`` voxels; neighbouring points of one patch share their error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.config import Config
from lidar_fg.pipeline.basemap import voxel_keys


@dataclass
class TimeRefineConfig(Config):
    """Gauss-Newton refinement of a frame's offset on co-visible moving surfaces."""

    enabled: bool = True
    max_distance_m: float = 0.25  # association gate, target point to its reference surface point
    min_normal_dot: float = 0.5  # the two scanner-oriented normals must agree this much (co-visible surface)
    normal_neighbors: int = 8  # points for a PCA normal (within one cloud)
    min_speed_m_s: float = 0.3  # reference points moving slower carry no time information
    min_matches: int = 8  # fewer matched target points: no refinement (the curve's peak stands)
    min_patches: int = 4  # fewer independent patches: no refinement
    patch_m: float = 0.3  # voxel of an independent surface patch (for the sigma)
    iterations: int = 15
    max_step_s: float = 0.05  # Gauss-Newton step limit
    huber_k: float = 1.345  # in residual scales
    max_shift_s: float = 0.1  # a refinement moving farther than this from the curve's peak is not trusted


@dataclass
class TimeRefinement:
    """Result of :func:`refine_offset`: ``ok`` False leaves the curve's estimate in place (``why`` says why)."""

    ok: bool
    offset: float = float("nan")
    sigma: float = float("nan")
    matches: int = 0
    patches: int = 0
    residual_scale_m: float = float("nan")
    iterations: int = 0
    why: str = ""


def normals(points: np.ndarray, toward: np.ndarray | None, k: int) -> np.ndarray:
    """PCA normals of ``points`` from their ``k`` nearest neighbours, oriented toward ``toward`` ((3,) or (n, 3))."""
    n = len(points)
    out = np.zeros((n, 3))
    if n < 3:
        return out
    k = min(k, n)
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    out = vecs[:, :, 0]
    if toward is not None:
        flip = np.einsum("ni,ni->n", out, np.broadcast_to(toward, points.shape) - points) < 0
        out[flip] *= -1
    return out


def refine_offset(
    q: np.ndarray, dt: np.ndarray, q_normals: np.ndarray, stamp: float, offset0: float,
    reference: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    cfg: TimeRefineConfig, shift=None,
) -> TimeRefinement:
    """Refine ``offset0`` (s) for target points ``q`` (map frame, at the registered pose), their times ``dt`` since
    ``stamp`` and scanner-oriented normals. ``reference``: (points, times, velocities, scanner-oriented normals) of
    the reference's moving points near the frame's time. ``shift(O)``: the placement's translation (or None)."""
    P, T, V, N = reference
    fast = np.linalg.norm(V, axis=1) >= cfg.min_speed_m_s
    P, T, V, N = P[fast], T[fast], V[fast], N[fast]
    if len(q) < cfg.min_matches or len(P) < cfg.min_matches:
        return TimeRefinement(False, why=f"{len(q)} target / {len(P)} moving reference points")
    O = float(offset0)
    h = 1e-3

    def sh(o: float) -> np.ndarray:
        return np.zeros(3) if shift is None else np.asarray(shift(o), float)

    scale, w_sum, used, patches, it = float("nan"), 0.0, np.zeros(0, bool), 0, 0
    for it in range(1, cfg.iterations + 1):
        tau = stamp + O + dt
        s0, ds = sh(O), (sh(O + h) - sh(O - h)) / (2 * h)
        qs = q + s0
        P_now = P + V * (stamp + O + float(np.mean(dt)) - T)[:, None]  # reference at the frame's mean instant
        dist, j = cKDTree(P_now).query(qs, distance_upper_bound=cfg.max_distance_m)
        ok = np.isfinite(dist)
        j = np.where(ok, j, 0)
        ok &= np.einsum("ni,ni->n", q_normals, N[j]) >= cfg.min_normal_dot
        if ok.sum() < cfg.min_matches:
            return TimeRefinement(False, O, matches=int(ok.sum()), iterations=it,
                                  why=f"{int(ok.sum())} co-visible matches")
        nj, pj, vj, tj = N[j[ok]], P[j[ok]], V[j[ok]], T[j[ok]]
        r = np.einsum("ni,ni->n", nj, qs[ok] - pj - vj * (tau[ok] - tj)[:, None])
        J = np.einsum("ni,ni->n", nj, ds - vj)
        scale = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 0.005)
        a = np.abs(r) / scale
        w = np.where(a <= cfg.huber_k, 1.0, cfg.huber_k / np.maximum(a, 1e-12))
        H = float(np.sum(w * J * J))
        if H <= 0:
            return TimeRefinement(False, O, why="no time information in the matches")
        step = float(np.clip(-np.sum(w * J * r) / H, -cfg.max_step_s, cfg.max_step_s))
        O += step
        w_sum, used = H, ok
        if abs(step) < 1e-5:
            break
    patches = len(np.unique(voxel_keys(q[used], cfg.patch_m)))
    if patches < cfg.min_patches:
        return TimeRefinement(False, O, matches=int(used.sum()), patches=patches, iterations=it,
                              why=f"{patches} independent patches")
    if abs(O - offset0) > cfg.max_shift_s:
        return TimeRefinement(False, O, matches=int(used.sum()), patches=patches, iterations=it,
                              why=f"moved {1e3 * (O - offset0):.0f} ms from the curve's peak")
    # points of one patch share their error: the information of used.sum() points counts as that of `patches`
    sigma = scale / np.sqrt(w_sum) * np.sqrt(used.sum() / patches)
    return TimeRefinement(True, O, float(sigma), int(used.sum()), patches, scale, it)
