"""Stage b (observation position identification): find the target rig among the reference's moving
clusters with the target's GNSS fixes, and give the target an initial global pose.

A mobile target with GNSS/AHRS gets ``T_world_sensor`` from the antenna position (minus the lever arm
rotated by the AHRS attitude). A fixed target with no position data gets it from coarse global
registration of its levelled frames against the base map (FPFH features + RANSAC, Open3D), refined by
point-to-plane ICP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.config import Config
from lidar_fg.geometry import T_from_rpy, make_T
from lidar_fg.pipeline.motion import Cluster, Track
from lidar_fg.types import AhrsSeries, GnssSeries


@dataclass
class LocateConfig(Config):
    match_radius: float = 1.0  # m, 2D distance between a cluster centroid and the GNSS antenna, plus half the
    # cluster's horizontal extent (a car's visible side is metres from its roof antenna)
    min_matches: int = 3  # a track needs this many matched clusters to be the rig
    fpfh_voxel: float = 0.5
    ransac_distance: float = 1.0
    ransac_iterations: int = 200_000
    ransac_confidence: float = 0.9999
    refine_max_distance: float = 1.0
    seed: int = 0


@dataclass
class RigObservation:
    """The rig as the reference sees it: matched clusters with their reference-clock times."""

    clusters: list[Cluster]
    track_ids: list[int]

    @property
    def times(self) -> np.ndarray:
        return np.array([c.t for c in self.clusters])

    @property
    def centroids(self) -> np.ndarray:
        return np.array([c.centroid for c in self.clusters]).reshape(-1, 3)


def identify_rig(tracks: list[Track], gnss_map: GnssSeries, cfg: LocateConfig) -> RigObservation | None:
    """Tracks whose clusters follow the GNSS antenna (map frame, GNSS time = reference time)."""
    chosen, ids = [], []
    for tr in tracks:
        pos = gnss_map.position_at(tr.times)
        d = np.linalg.norm(tr.centroids[:, :2] - pos[:, :2], axis=1)
        half = np.array([0.5 * np.max((c.bbox_max - c.bbox_min)[:2]) for c in tr.clusters])
        near = np.isfinite(d) & (d <= cfg.match_radius + half)
        if near.sum() >= min(cfg.min_matches, len(tr.clusters)) and near.mean() >= 0.5:
            chosen += [c for c, ok in zip(tr.clusters, near, strict=True) if ok]
            ids.append(tr.id)
    if not chosen:
        return None
    chosen.sort(key=lambda c: c.t)
    return RigObservation(chosen, ids)


def attitude_at(ahrs: AhrsSeries, stamp: float) -> np.ndarray:
    """AHRS roll, pitch, yaw (deg) interpolated at a scanner-clock stamp (yaw unwrapped)."""
    rpy = ahrs.rpy_deg.copy()
    rpy[:, 2] = np.degrees(np.unwrap(np.radians(rpy[:, 2])))
    return np.array([np.interp(stamp, ahrs.stamp, rpy[:, a]) for a in range(3)])


def pose_from_gnss_ahrs(
    stamp: float, offset_guess: float, gnss_map: GnssSeries, ahrs: AhrsSeries | None, lever_arm: np.ndarray | None
) -> np.ndarray | None:
    """Initial ``T_map_sensor`` of a mobile target frame from GNSS at ``stamp + offset_guess`` and AHRS at ``stamp``."""
    p_ant = gnss_map.position_at(stamp + offset_guess)
    if not np.all(np.isfinite(p_ant)):
        t = np.clip(stamp + offset_guess, gnss_map.t[0], gnss_map.t[-1])
        p_ant = gnss_map.position_at(t)
    R = T_from_rpy(*np.radians(attitude_at(ahrs, stamp)))[:3, :3] if ahrs is not None and len(ahrs) else np.eye(3)
    arm = np.zeros(3) if lever_arm is None else np.asarray(lever_arm, float)
    return make_T(R, p_ant - R @ arm)


def global_registration(
    source_level: np.ndarray, target_map: np.ndarray, cfg: LocateConfig
) -> tuple[np.ndarray, float]:
    """Coarse ``T_map_level`` by FPFH + RANSAC (Open3D) refined with point-to-plane ICP; returns (T, fitness)."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prep(p: np.ndarray):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc = pc.voxel_down_sample(cfg.fpfh_voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_voxel * 2.5, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_voxel * 5, max_nn=100))
        return pc, f

    o3d.utility.random.seed(cfg.seed)
    src, fs = prep(source_level)
    dst, fd = prep(target_map)
    res = reg.registration_ransac_based_on_feature_matching(
        src,
        dst,
        fs,
        fd,
        True,
        cfg.ransac_distance,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(cfg.ransac_distance),
        ],
        reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence),
    )
    fine = reg.registration_icp(
        src, dst, cfg.refine_max_distance, res.transformation, reg.TransformationEstimationPointToPlane()
    )
    return np.asarray(fine.transformation), float(fine.fitness)
