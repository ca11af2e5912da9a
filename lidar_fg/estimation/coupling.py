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

import numpy as np

from lidar_fg.estimation.factors import FactorConfig
from lidar_fg.estimation.measurements import Navigation
from lidar_fg.guarantee.position import Placement, TargetPose, translation_covariance


def gnss_sigmas(nav: Navigation, t: float, cfg: FactorConfig) -> np.ndarray | None:
    """Map-frame sigmas (x, y, z; m) of the GNSS position at GNSS time ``t`` as the GNSS factor uses them, or None."""
    if nav.track is None or not nav.track.covers(t, cfg.gnss_max_gap):
        return None
    s = nav.track.sigma_at(t) * cfg.gnss_sigma_inflation
    return np.array([s, s, s * cfg.gnss_sigma_vertical_ratio])


def placement(pose: TargetPose, nav: Navigation, cfg: FactorConfig, map_inflation: float,
              max_retained: float) -> Placement:
    """The frame's position for candidate offsets (see the module docstring). Along each probed direction ``u``
    with retained fraction ``r`` the GNSS sensor position at ``stamp + d`` gets weight ``w = r`` (1 beyond
    ``max_retained``) against the registration, and variance ``(1 - w)^2 var_reg + w^2 var_gnss``; the other
    directions keep the registration's covariance (information / ``map_inflation``, as the map factor uses it).
    Without probes or GNSS: the registration for every ``d`` (``shift`` None)."""
    cov = translation_covariance(pose, map_inflation)
    s_now = gnss_sigmas(nav, pose.stamp, cfg)
    if pose.probe is None or s_now is None:
        return Placement(cov)
    U = pose.probe / np.linalg.norm(pose.probe, axis=1, keepdims=True)
    w = np.where(pose.retained > max_retained, 1.0, pose.retained)
    rest = np.eye(3) - U.T @ U  # the probes are orthonormal (along and across the velocity)
    var_gnss = np.diag(s_now**2)
    cov_out = rest @ cov @ rest
    for u, wi in zip(U, w, strict=True):
        var_reg = float(u @ cov @ u) if wi < 1 else 0.0
        cov_out += ((1 - wi) ** 2 * var_reg + wi**2 * float(u @ var_gnss @ u)) * np.outer(u, u)
    x_reg, R, lever = pose.T_map_sensor[:3, 3], pose.T_map_sensor[:3, :3], nav.lever_arm_sensor

    def shift(d: float) -> np.ndarray:
        t = pose.stamp + d
        if gnss_sigmas(nav, t, cfg) is None:
            return np.zeros(3)
        return (w * (U @ (nav.track.position(t) - R @ lever - x_reg))) @ U

    return Placement(cov_out, shift)
