"""Extrinsic refinement of a real rig's fixed targets against its reference LiDAR, from one instant: ground
planes (roll, pitch, z), a yaw scan, coarse-to-fine G-ICP (SensorsCalibration's lidar2lidar recipe, with
G-ICP); consistency checks where no second instant exists. Method and measured numbers:
``docs/integrity_real.md``.

Frames: ``reference`` (the reference LiDAR's sensor frame, the world of a 1-frame dataset), ``sensor``
(the target's); an extrinsic is ``T_reference_sensor``.

    ex = refine_extrinsic(reference_points, target_points, T_reference_sensor_rough)
    ex.T, ex.summary()
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.geometry import T_from_rpy, invert, make_T, rot_z, rotation_angle_deg, rpy_from_T
from lidar_fg.pipeline.preprocess import level_rotation, ransac_plane, voxel_downsample
from lidar_fg.registration import RegistrationConfig, prepare, register

GICP_STAGES = ((2.0, 0.4), (1.0, 0.2), (0.5, 0.1), (0.25, 0.1))  # (max correspondence distance, voxel), m
MIN_RANGE_M = 1.0  # target points closer than this (the rig's own body, near-field noise) are not used
# yaw scan: 1-deg steps over the full circle; score = share of the target's points above the ground (>= 0.3 m,
# 3-30 m from it, 0.2 m voxels, at most 5000) with a reference point above the ground within 0.3 m
YAW_SCAN = {"step_deg": 1.0, "inlier_m": 0.3, "min_height_m": 0.3, "range_m": (3.0, 30.0), "voxel_m": 0.2,
            "max_points": 5000, "distinct_deg": 10.0}
# ground planes (:func:`~lidar_fg.pipeline.preprocess.ransac_plane`): any orientation, 0.15 m inliers, 400
# triangles from all points then 4000 scoring points; normal on the origin's side, offset d >= 0 (origin height)
PLANE_RANSAC = {"distance": 0.15, "iterations": 400, "sample_size": 4000, "max_tilt_deg": None,
                "orient": "origin", "hypotheses_from": "all", "min_inliers": 0}
REFERENCE_GROUND_RADIUS_M = 25.0  # the reference's ground plane is fitted on its points within this (xy)


def _plane(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    plane = ransac_plane(points, rng, **PLANE_RANSAC)
    assert plane is not None  # no tilt limit, no inlier minimum: there is always a best hypothesis
    return plane


def _dev(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Rotation (deg, 2 decimals) and translation (m, 3 decimals) of ``A^-1 B``."""
    E = invert(A) @ B
    return round(float(rotation_angle_deg(E[:3, :3])), 2), round(float(np.linalg.norm(E[:3, 3])), 3)


@dataclass
class Extrinsic:
    """``T_reference_sensor``: rough (the file), ground-aligned (roll, pitch, z from the ground planes; yaw,
    x, y rough, as SensorsCalibration starts), yaw-scanned (:func:`yaw_scan`), refined (G-ICP against the
    reference cloud; ``sigma_*``: its formal 1-sigma, the largest rotation / translation axis)."""

    T_rough: np.ndarray
    T_ground: np.ndarray
    T: np.ndarray
    fitness: float
    inlier_rmse: float
    T_scan: np.ndarray | None = None
    scan: dict = field(default_factory=dict)
    sigma_deg: float = float("nan")
    sigma_m: float = float("nan")

    def summary(self) -> dict:
        r0, t0 = _dev(self.T_rough, self.T)
        r1, t1 = _dev(self.T_ground, self.T)
        out = {
            "rough_rpy_deg": np.degrees(rpy_from_T(self.T_rough)).round(1).tolist(),
            "rough_t_m": self.T_rough[:3, 3].round(3).tolist(),
            "refined_rpy_deg": np.degrees(rpy_from_T(self.T)).round(2).tolist(),
            "refined_t_m": self.T[:3, 3].round(3).tolist(),
            "refinement_from_rough": f"{r0} deg, {t0} m",
            "refinement_from_ground_aligned": f"{r1} deg, {t1} m",
        }
        if self.T_scan is not None:
            r2, t2 = _dev(self.T_scan, self.T)
            out["yaw_scan"] = (f"{self.scan['offset_deg']:+.0f} deg from the rough yaw: inlier share "
                               f"{self.scan['score']:.3f} (at the rough yaw {self.scan['score_rough']:.3f}, best "
                               f">10 deg away {self.scan['runner_up']:.3f}; {self.scan['n_points']} points)")
            out["refinement_from_yaw_scan"] = f"{r2} deg, {t2} m"
        out |= {"gicp_fitness_0.25m": round(self.fitness, 3), "gicp_inlier_rmse_m": round(self.inlier_rmse, 3),
                "gicp_sigma": f"{self.sigma_deg:.3f} deg, {self.sigma_m:.4f} m"}
        return out


def ground_planes(reference: np.ndarray, points_sensor: np.ndarray, rng: np.random.Generator
                  ) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Ground planes ``n . p + d = 0`` of the reference (its points within ``REFERENCE_GROUND_RADIUS_M``) and
    of the target (in its sensor frame), in that order from ``rng``: ``(n_ref, d_ref, n_sensor, d_sensor)``."""
    n_top, d_top = _plane(reference[np.linalg.norm(reference[:, :2], axis=1) < REFERENCE_GROUND_RADIUS_M], rng)
    n_s, d_s = _plane(points_sensor, rng)
    return n_top, d_top, n_s, d_s


def yaw_scan(top: np.ndarray, n_top: np.ndarray, d_top: float, pts: np.ndarray, T_ground: np.ndarray,
             rng: np.random.Generator, p: dict = YAW_SCAN) -> tuple[np.ndarray, dict]:
    """Yaw about the vertical through the sensor, roll / pitch / translation of ``T_ground`` kept: the yaw
    (1-deg grid, full circle) that puts most of the target's non-ground points next to the reference's
    (SensorsCalibration searches yaw too, +-48 deg). Returns the transform and the scan's scores."""
    r = np.linalg.norm(pts, axis=1)
    Q = pts[(r >= p["range_m"][0]) & (r <= p["range_m"][1])]
    Q = Q[voxel_downsample(Q, p["voxel_m"])]
    W = Q @ T_ground[:3, :3].T + T_ground[:3, 3]
    Q = W[W @ n_top + d_top >= p["min_height_m"]] - T_ground[:3, 3]  # world offsets from the sensor
    if len(Q) > p["max_points"]:
        Q = Q[rng.choice(len(Q), p["max_points"], replace=False)]
    ref = top[(top @ n_top + d_top >= p["min_height_m"]) & (np.linalg.norm(top, axis=1) >= MIN_RANGE_M)]
    tree = cKDTree(ref)
    yaws = np.radians(np.arange(-180.0, 180.0, p["step_deg"]))
    score = np.zeros(len(yaws))
    for i, a in enumerate(yaws):
        d, _ = tree.query(Q @ rot_z(a).T + T_ground[:3, 3], distance_upper_bound=p["inlier_m"])
        score[i] = float(np.mean(np.isfinite(d))) if len(Q) else 0.0
    b = int(np.argmax(score))
    deg = np.degrees(yaws)
    far = np.abs((deg - deg[b] + 180) % 360 - 180) > p["distinct_deg"]
    info = {"offset_deg": float(deg[b]), "score": round(float(score[b]), 4),
            "score_rough": round(float(score[np.argmin(np.abs(deg))]), 4),
            "runner_up": round(float(score[far].max()), 4) if far.any() else float("nan"), "n_points": len(Q)}
    return make_T(rot_z(yaws[b]) @ T_ground[:3, :3], T_ground[:3, 3]), info


def gicp_refine(top: np.ndarray, pts: np.ndarray, T: np.ndarray, prepared: dict | None = None):
    """Coarse-to-fine G-ICP of ``pts`` onto ``top`` from ``T`` (``GICP_STAGES``); (T, last result).
    ``prepared``: a cache of the prepared clouds per voxel size (both clouds prepared once per size)."""
    prepared = {} if prepared is None else prepared
    res = None
    for mcd, vox in GICP_STAGES:
        cfg = RegistrationConfig(voxel_size=vox, max_correspondence_distance=mcd, max_iterations=50)
        if vox not in prepared:
            prepared[vox] = (prepare(top, cfg), prepare(pts, cfg))
        res = register(*prepared[vox], T, cfg)
        T = res.T_target_source
    return T, res


def refine_extrinsic(top: np.ndarray, pts: np.ndarray, T_rough: np.ndarray, seed: int = 0,
                     scan: bool = True) -> Extrinsic:
    """Ground-plane alignment (roll, pitch, z), a yaw scan (``scan``), then coarse-to-fine G-ICP against the
    reference cloud ``top``. G-ICP from the rough extrinsic itself does not converge on the real_world scenes:
    its roll/pitch leave the target's ground tilted by 50-75 deg (SensorsCalibration also replaces them by the
    ground fit); on the hesai scene the file's roll/pitch are 0 for QTs tilted 35-69 deg and one rough yaw is
    44 deg off (G-ICP from the ground-aligned pose then slides 10.7 m away), hence the yaw scan."""
    rng = np.random.default_rng(seed)
    pts = pts[np.linalg.norm(pts, axis=1) >= MIN_RANGE_M]
    n_top, d_top, n_s, d_s = ground_planes(top, pts, rng)
    R_ms = level_rotation(n_top).T @ level_rotation(n_s)  # sensor ground normal -> reference ground normal
    roll, pitch, _ = rpy_from_T(make_T(R_ms))
    yaw = float(rpy_from_T(T_rough)[2])
    x, y = T_rough[0, 3], T_rough[1, 3]
    z = (d_s - d_top - n_top[0] * x - n_top[1] * y) / n_top[2]  # both ground planes coincide
    T_ground = T_from_rpy(roll, pitch, yaw, [x, y, z])
    T_scan, info = yaw_scan(top, n_top, d_top, pts, T_ground, rng) if scan else (None, {})
    T, res = gicp_refine(top, pts, T_scan if scan else T_ground)
    sig = res.sigmas if res.ok else np.full(6, np.nan)
    return Extrinsic(T_rough, T_ground, T, float(res.fitness), float(res.inlier_rmse), T_scan, info,
                     float(np.degrees(np.max(sig[:3]))), float(np.max(sig[3:])))


def extrinsic_spread(extr: dict[str, Extrinsic], targets: tuple[str, ...]) -> dict:
    """Largest deviation of each target's refined extrinsic from its first scene's (``extr`` keyed
    ``<scene>/<target>``, scenes in name order): the same rig seen in several scenes."""
    out = {}
    for tg in targets:
        Ts = [e.T for k, e in sorted(extr.items()) if k.endswith("/" + tg)]
        if len(Ts) < 2:
            continue
        dev = [invert(Ts[0]) @ T for T in Ts[1:]]
        out[tg] = (f"{max(rotation_angle_deg(E[:3, :3]) for E in dev):.2f} deg, "
                   f"{max(np.linalg.norm(E[:3, 3]) for E in dev):.3f} m over {len(Ts)} scenes")
    return out


def extrinsic_checks(top: np.ndarray, targets: dict[str, np.ndarray], extr: dict[str, Extrinsic],
                     n_starts: int = 4, yaw_deg: float = 5.0, xy_m: float = 0.3, seed: int = 0) -> dict:
    """Consistency of one scene's refined extrinsics where no second scene of the rig exists (hesai).
    ``top``: the reference's points; ``targets``: target -> its points (sensor frame); ``extr``: target -> its
    refined extrinsic.

    * ``basin``: G-ICP (the same stages) from ``n_starts`` perturbed starts (yaw +-``yaw_deg``, x/y
      +-``xy_m`` around the yaw-scanned pose): largest deviation of the result from the refined extrinsic;
    * ``pairwise``: each pair of targets registered directly onto each other (G-ICP 1.0 / 0.5 / 0.25 m from
      the composed extrinsics ``T_ref_a^-1 T_ref_b``): the correction G-ICP makes (0 = a closed loop), with the
      pair's overlap (fitness at 0.25 m);
    * ``ground``: the target's ground plane (its own points) against the reference's, after refinement."""
    rng = np.random.default_rng(seed)
    pts = {tg: P[np.linalg.norm(P, axis=1) >= MIN_RANGE_M] for tg, P in targets.items()}
    n_top, d_top = _plane(top[np.linalg.norm(top[:, :2], axis=1) < REFERENCE_GROUND_RADIUS_M],
                          np.random.default_rng(seed))
    out: dict = {"basin": {}, "pairwise": {}, "ground": {}}
    for tg in targets:
        ex = extr[tg]
        T0 = ex.T_scan if ex.T_scan is not None else ex.T_ground
        prepared: dict = {}
        devs = []
        for _ in range(n_starts):
            Rz = rot_z(np.radians(rng.uniform(-yaw_deg, yaw_deg)))
            Ts = make_T(Rz @ T0[:3, :3], T0[:3, 3] + np.r_[rng.uniform(-xy_m, xy_m, 2), 0.0])
            devs.append(_dev(ex.T, gicp_refine(top, pts[tg], Ts, prepared)[0]))
        out["basin"][tg] = (f"{max(d[0] for d in devs):.2f} deg, {max(d[1] for d in devs):.3f} m "
                            f"(largest of {n_starts} starts)")
        n_s, d_s = _plane(pts[tg], np.random.default_rng(seed))
        n_w = ex.T[:3, :3] @ n_s
        h = d_s - n_w @ ex.T[:3, 3]  # the target's ground plane in the reference frame: n_w . p + h = 0
        out["ground"][tg] = (f"{np.degrees(np.arccos(min(1.0, abs(float(n_w @ n_top))))):.2f} deg, "
                             f"{abs(h - d_top):.3f} m from the reference's ground")
    names = list(targets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            T0 = invert(extr[a].T) @ extr[b].T
            T, res = T0, None
            for mcd, vox in GICP_STAGES[1:]:
                cfg = RegistrationConfig(voxel_size=vox, max_correspondence_distance=mcd, max_iterations=50)
                res = register(prepare(pts[a], cfg), prepare(pts[b], cfg), T, cfg)
                T = res.T_target_source
            r, t = _dev(T0, T)
            out["pairwise"][f"{a}-{b}"] = f"{r} deg, {t} m (overlap: fitness {res.fitness:.3f})"
    return out
