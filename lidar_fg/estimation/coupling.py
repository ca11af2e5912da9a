"""Pose-time coupling of a moving target with navigation: where the target was for a candidate clock offset.

A registered frame of a moving target is only as well placed as its registration: on a flat deck or along a
corridor G-ICP hardly moves its initial pose (GNSS at the raw stamp), so the frame sits ``speed x offset error``
away from the truth, and the time match of its moving points measures that error instead of the clock (rooftop
evaluation seed 1004: 0.25 m, the match +100-280 ms off). The registration's basin probe
(:func:`lidar_fg.guarantee.position.probe_basin`) measures, along the velocity, how much of its start a
registration keeps, along and across the velocity. :func:`placement` places the frame, for each candidate offset
``d``, between the registration and where GNSS says it was at ``stamp + d``, by that fraction in each probed
direction. The covariance of that position goes with it (``docs/similarity.md``,
pose coupling).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.estimation.factors import FactorConfig, across_track_residual
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.guarantee.position import Placement, TargetPose, position_covariance, translation_covariance
from lidar_fg.pipeline.locate import pose_from_gnss_ahrs
from lidar_fg.pipeline.preprocess import PreprocessConfig, preprocess_target


def gnss_sigmas(nav: Navigation, t: float, cfg: FactorConfig) -> np.ndarray | None:
    """Map-frame sigmas (x, y, z; m) of the GNSS position at GNSS time ``t`` as the GNSS factor uses them, or None."""
    if nav.track is None or not nav.track.covers(t, cfg.gnss_max_gap):
        return None
    s = nav.track.sigma_at(t) * cfg.gnss_sigma_inflation
    return np.array([s, s, s * cfg.gnss_sigma_vertical_ratio])


def _gnss_displacement(pose: TargetPose, nav: Navigation, cfg: FactorConfig):
    """``d -> g(stamp + d) - R lever - x_reg``: from the registered sensor position to where GNSS puts the sensor at
    candidate offset ``d`` (zero where GNSS does not cover that time)."""
    x_reg, R, lever = pose.T_map_sensor[:3, 3], pose.T_map_sensor[:3, :3], nav.lever_arm_sensor

    def displacement(d: float) -> np.ndarray:
        t = pose.stamp + d
        if gnss_sigmas(nav, t, cfg) is None:
            return np.zeros(3)
        return nav.track.position(t) - R @ lever - x_reg

    return displacement


def fused_placement(pose: TargetPose, nav: Navigation, cfg: FactorConfig, map_inflation: float) -> Placement | None:
    """Without probes: the frame placed, for each candidate offset ``d``, at the minimum-variance fusion of its
    registration (covariance ``C_r``: information / ``map_inflation``) and the GNSS sensor position at
    ``stamp + d`` (``C_g``): ``x(d) = x_r + W (g(stamp + d) - x_r)``, ``W = C_r (C_r + C_g)^-1``, covariance
    ``(I - W) C_r (I - W)' + W C_g W'``. Along a direction the registration barely constrains (a flat deck) the
    frame follows GNSS at the candidate time, so the time match no longer measures the registration's start.
    None without GNSS at the stamp."""
    s_now = gnss_sigmas(nav, pose.stamp, cfg)
    if s_now is None or not pose.result.ok:
        return None
    C_r, C_g = translation_covariance(pose, map_inflation), np.diag(s_now**2)
    W = C_r @ np.linalg.inv(C_r + C_g)
    I_W = np.eye(3) - W
    displacement = _gnss_displacement(pose, nav, cfg)
    return Placement(I_W @ C_r @ I_W.T + W @ C_g @ W.T, lambda d: W @ displacement(d))


def placement(pose: TargetPose, nav: Navigation, cfg: FactorConfig, map_inflation: float,
              max_retained: float, fuse: bool = False) -> Placement | None:
    """The frame's position for candidate offsets (see the module docstring). Along each probed direction ``u``
    with retained fraction ``r`` the GNSS sensor position at ``stamp + d`` gets weight ``w = r`` (1 beyond
    ``max_retained``) against the registration, and variance ``(1 - w)^2 var_reg + w^2 var_gnss``; the other
    directions keep the registration's covariance (information / ``map_inflation``, as the map factor uses it).
    Without probes or GNSS (a fixed target, or one too slow for its clock to move it): None; the time match is then
    made at the registered pose and, for a moving target, coupled to the estimated pose in the graph
    (``FactorConfig.time_match_on_pose``). (A fixed target's pose error is common to all its frames and its smoothed
    pose far better than one frame's registration: that frame's covariance would not be its time match's.)"""
    if pose.probe is None and fuse:
        return fused_placement(pose, nav, cfg, map_inflation)
    s_now = None if pose.probe is None else gnss_sigmas(nav, pose.stamp, cfg)
    if s_now is None:
        return None
    cov = translation_covariance(pose, map_inflation)
    U = pose.probe / np.linalg.norm(pose.probe, axis=1, keepdims=True)
    w = np.where(pose.retained > max_retained, 1.0, pose.retained)
    rest = np.eye(3) - U.T @ U  # the probes are orthonormal (along and across the velocity)
    var_gnss = np.diag(s_now**2)
    cov_out = rest @ cov @ rest
    for u, wi in zip(U, w, strict=True):
        var_reg = float(u @ cov @ u) if wi < 1 else 0.0
        cov_out += ((1 - wi) ** 2 * var_reg + wi**2 * float(u @ var_gnss @ u)) * np.outer(u, u)
    displacement = _gnss_displacement(pose, nav, cfg)
    return Placement(cov_out, lambda d: (w * (U @ displacement(d))) @ U)


@dataclass
class CoarseOffset:
    """The clock offset at which a navigated target's frames, placed by GNSS and AHRS alone, best fit the static
    map (:func:`coarse_offset`); ``offset`` NaN when no minimum stands out (``contrast`` below the threshold)."""

    offset: float
    offsets: np.ndarray = field(repr=False)
    cost: np.ndarray = field(repr=False)  # summed over the sampled frames, per candidate
    contrast: float = 0.0  # (median - min) / median of the summed cost
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)


def coarse_offset(map_points: np.ndarray, frames, stamps: np.ndarray, nav: Navigation, window: tuple[float, float],
                  step: float = 0.02, n_frames: int = 8, n_points: int = 1000, truncation: float = 1.0,
                  min_contrast: float = 0.05, preprocess: PreprocessConfig | None = None,
                  tree: cKDTree | None = None) -> CoarseOffset:
    """Where the static map says the clock is, before any registration: for candidate offsets ``d`` in ``window``
    (grid ``step``), ``n_frames`` of the target ``frames`` (indexable, with their ``stamps``) spread over them are
    placed at GNSS(``stamp + d``) and AHRS(``stamp``) and scored by their truncated squared distance to
    ``map_points``; the best ``d`` of the summed cost. A moving target's registration starts from that pose, so its
    basin is not the raw stamp's (street development seed 201: 0.43 s at car speed, 4 m off, locked there). Needs
    GNSS (else NaN). ``tree``: a prebuilt ``cKDTree(map_points)`` (online, called per frame)."""
    offsets = np.arange(np.ceil(window[0] / step), np.floor(window[1] / step) + 1) * step
    nothing = CoarseOffset(float("nan"), offsets, np.full(len(offsets), np.nan))
    if nav.gnss is None or nav.track is None or not len(map_points):
        return nothing
    stamps = np.asarray(stamps, float)
    covered = [k for k in range(len(stamps)) if nav.track.covers(stamps[k] + 0.5 * (window[0] + window[1]))]
    if not covered:
        return nothing
    pick = np.unique(np.asarray(covered)[np.linspace(0, len(covered) - 1, min(n_frames, len(covered))).astype(int)])
    tree = tree if tree is not None else cKDTree(map_points)
    rng = np.random.default_rng(0)
    total = np.zeros(len(offsets))
    used = []
    for k in pick:
        prep = preprocess_target(frames[int(k)], preprocess or PreprocessConfig(voxel_size=0.2), level=False)
        pts = prep.points
        if len(pts) < 50:
            continue
        dt = prep.t if prep.t is not None else np.zeros(len(pts))
        if len(pts) > n_points:
            sel = rng.choice(len(pts), n_points, replace=False)
            pts, dt = pts[sel], dt[sel]
        for i, d in enumerate(offsets):
            # every point at its own time: a car moves a metre during a 10 Hz sweep
            T = pose_from_gnss_ahrs(stamps[k], float(d), nav.gnss, nav.ahrs, nav.lever_arm_sensor)
            moved = nav.gnss.position_at(stamps[k] + d + dt) - nav.gnss.position_at(stamps[k] + d)
            moved[~np.isfinite(moved)] = 0.0
            dist, _ = tree.query(pts @ T[:3, :3].T + T[:3, 3] + moved, distance_upper_bound=truncation)
            total[i] += float(np.mean(np.minimum(dist, truncation) ** 2))
        used.append(int(k))
    if not used:
        return nothing
    med, i = float(np.median(total)), int(np.argmin(total))
    contrast = (med - float(total[i])) / med if med > 0 else 0.0
    # a minimum on the window's edge is a slope, not a fit (randomised evaluation seed 1002: -0.6 s at the edge,
    # truth +0.02 s; trusted, it locked the clock 0.6 s off)
    interior = 2 <= i <= len(total) - 3
    best = float(offsets[i]) if contrast >= min_contrast and interior else float("nan")
    return CoarseOffset(best, offsets, total, contrast, np.asarray(used))


def single_frame_offset_sigma(m: FrameMeasurements, nav: Navigation, offset: float, cfg: FactorConfig,
                              min_speed: float = 0.2) -> float:
    """The offset sigma (s) that one frame's map registration and GNSS give on their own: the position sigmas
    along the GNSS velocity over the speed. The graph's marginal for a frame without time evidence of its own
    (``unverifiable``) averages this over many frames as if their registration errors were independent; they are
    not (one deck, one facade, one bias: rooftop development seed 203 was 70 ms off with sigma 14 ms), so such a
    frame's sigma is at least this; along the velocity the registration's variance is at least what its residual to
    GNSS across the track shows beyond GNSS noise (:func:`~lidar_fg.estimation.factors.across_track_residual`).
    0 when the target is slower than ``min_speed`` or lacks map or GNSS."""
    if not m.has_map or nav.track is None:
        return 0.0
    cap = cfg.prior_offset_sigma  # a frame whose own map says nothing along the velocity: no more than the prior
    t = m.stamp + offset
    if not np.isfinite(t) or not nav.track.covers(t, cfg.gnss_max_gap):
        return 0.0
    v = nav.track.velocity(t)
    speed = float(np.linalg.norm(v))
    s = gnss_sigmas(nav, t, cfg)
    if speed < min_speed or s is None:
        return 0.0
    cov = position_covariance(m.map_information, m.T_map_sensor[:3, :3])
    u = v / speed
    var = float(u @ cov @ u)
    across = across_track_residual(m, nav, cfg, offset)
    if across is not None:  # off across the track beyond GNSS noise: as far off along it, where the clock absorbs it
        var = max(var, across[0] ** 2 - across[1])
    return float(min(np.sqrt(var + u @ np.diag(s**2) @ u) / speed, cap))
