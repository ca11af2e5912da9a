"""Stage b (observation position identification): find the target rig among the reference's moving
clusters with the target's GNSS fixes, and give the target an initial global pose.

A mobile target with GNSS/AHRS gets ``T_world_sensor`` from the antenna position (minus the lever arm
rotated by the AHRS attitude). A fixed target with no position data gets it from global registration of its
levelled frames against the gravity-aligned base map: a 4-DoF search (exhaustive yaw, bird's-eye correlation
of above-ground structure for x, y; height from the ground), the best distinct hypotheses refined by G-ICP and
re-scored on structure, with an ambiguity flag (docs/pipeline.md has the measured numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lidar_fg.config import Config
from lidar_fg.geometry import T_from_rpy, make_T
from lidar_fg.pipeline.motion import Cluster, ClusterSeries, Track
from lidar_fg.pipeline.preprocess import voxel_downsample
from lidar_fg.types import AhrsSeries, GnssSeries


@dataclass
class LocateConfig(Config):
    match_radius: float = 1.0  # m, 2D distance between a cluster centroid and the GNSS antenna, plus half the
    # cluster's horizontal extent (a car's visible side is metres from its roof antenna)
    min_matches: int = 3  # a track needs this many matched clusters to be the rig
    # global registration of a fixed target with no pose data (levelled source vs gravity-aligned map)
    method: str = "bev"  # "bev": exhaustive yaw + bird's-eye correlation, G-ICP re-scoring; "fpfh_ransac": Open3D
    yaw_step_deg: float = 2.0  # exhaustive yaw search step
    bev_cell: float = 0.5  # m, bird's-eye occupancy cell
    bev_dilate: int = 1  # cells the map occupancy is dilated by (tolerance for yaw steps and levelling)
    ground_cell: float = 2.0  # m, cells whose lowest point is the local ground (structure and height offset)
    structure_min: float = 0.3  # m above the local ground: the structure used in the search
    structure_max: float = 4.0
    peaks_per_yaw: int = 3
    hypotheses: int = 6  # distinct (yaw, x, y) hypotheses refined by G-ICP and re-scored
    distinct_distance: float = 3.0  # m, hypotheses closer than this and distinct_yaw_deg are one
    distinct_yaw_deg: float = 10.0
    hypothesis_voxel: float = 0.8  # m, G-ICP downsampling when refining and re-scoring the hypotheses
    hypothesis_distances: tuple[float, ...] = (3.0, 1.0)  # their G-ICP max correspondence distances
    refine_voxel: float = 0.3  # the winner's final G-ICP refinement
    refine_distances: tuple[float, ...] = (1.0, 0.5)
    score_distance: float = 0.5  # m, re-scoring: share of source structure points with a map point this close
    ambiguity_ratio: float = 0.85  # second-best / best score at or above this: ambiguous (playground: 0.31-0.73)
    # free-space check of the hypotheses: the share of the source's structure that lands where the reference saw
    # empty space (docs/pipeline.md: correct poses 0.1-2.5 %, wrong ones 7-56 % on development seeds)
    max_contradicted: float = 0.05  # a hypothesis above this is contradicted by the reference
    min_score: float = 0.5  # a pose explaining less than this share of the source's structure is not verified
    free_voxel: float = 0.4  # m, cells of the reference's free space
    free_sweeps: int = 10  # reference sweeps (spread over the recording) whose rays give the free space
    free_max_rays: int = 30_000  # rays per sweep
    workers: int = 1  # FFT and G-ICP threads; 1 is faster here (small problems; 2 threads: 4.4 s vs 1.9 s under load)
    fpfh_voxel: float = 0.5
    ransac_distance: float = 1.0
    ransac_iterations: int = 200_000
    ransac_confidence: float = 0.9999
    refine_max_distance: float = 1.0
    seed: int = 0

    choices = {"method": ("bev", "fpfh_ransac")}


@dataclass
class RigObservation(ClusterSeries):
    """The rig as the reference sees it: matched clusters with their reference-clock times."""

    clusters: list[Cluster]
    track_ids: list[int]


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
    """AHRS roll, pitch, yaw (deg) interpolated at a scanner-clock stamp (roll and yaw unwrapped: an upside-down
    scanner's roll crosses +-180 deg, and interpolating through 0 turned it the right way up)."""
    rpy = ahrs.rpy_deg.copy()
    for a in (0, 2):
        rpy[:, a] = np.degrees(np.unwrap(np.radians(rpy[:, a])))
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


@dataclass
class GlobalRegistration:
    """Result of :func:`global_registration`. Unpacks as ``T, fitness = global_registration(...)``.

    ``ambiguous`` flags an unreliable result: the best and the second-best *distinct* refined hypotheses
    (more than ``distinct_distance`` m or ``distinct_yaw_deg`` apart) score alike (``score_ratio`` =
    second / best >= ``LocateConfig.ambiguity_ratio``), as in a near-symmetric scene.
    ``contradicted``: the share of the source's structure that lands in the reference's free space (NaN when no
    free space was given). ``verified``: neither ambiguous nor contradicted (``LocateConfig.max_contradicted``);
    an unverified pose is a guess, and the sync outputs say so (``docs/pipeline.md``).
    """

    T_map_level: np.ndarray
    fitness: float  # share of the (0.3 m downsampled) source points within ``score_distance`` of the map
    score: float  # the same share over the source's above-ground structure only: what hypotheses are ranked by
    ambiguous: bool
    score_ratio: float  # second-best distinct hypothesis' score / best (0 when there is none)
    hypotheses: list[tuple[float, np.ndarray]] = field(default_factory=list, repr=False)  # (score, T), best first
    method: str = "bev"
    seconds: float = 0.0
    contradicted: float = float("nan")
    hypothesis_contradicted: list[float] = field(default_factory=list, repr=False)  # per entry of ``hypotheses``
    max_contradicted: float = float("inf")
    min_score: float = 0.0

    @property
    def verified(self) -> bool:
        return not self.ambiguous and not self.contradicted > self.max_contradicted and self.score >= self.min_score

    def describe(self) -> str:
        """Why the pose is not verified ("" when it is)."""
        if self.contradicted > self.max_contradicted:
            return (f"{100 * self.contradicted:.0f} % of the target's structure lies where the reference saw free "
                    f"space")
        if self.score < self.min_score:
            return f"the map explains only {100 * self.score:.0f} % of the target's structure"
        if self.ambiguous:
            return f"a distinct runner-up scores {self.score_ratio:.2f} of the best"
        return ""

    def __iter__(self):
        return iter((self.T_map_level, self.fitness))


def _structure_mask(points: np.ndarray, cfg: LocateConfig) -> np.ndarray:
    """Points standing ``structure_min``..``structure_max`` m above the local ground (lowest point of each
    ``ground_cell``): poles, trunks, walls, furniture. Both clouds are levelled, so this is the same set in both."""
    if not len(points):
        return np.zeros(0, bool)
    keys = np.floor(points[:, :2] / cfg.ground_cell).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    ground = np.full(inv.max() + 1, np.inf)
    np.minimum.at(ground, inv, points[:, 2])
    h = points[:, 2] - ground[inv]
    return (h > cfg.structure_min) & (h < cfg.structure_max)


def _structure(points: np.ndarray, cfg: LocateConfig) -> np.ndarray:
    return points[_structure_mask(points, cfg)]


def _persistent(points: np.ndarray, frame_ids: np.ndarray, voxel: float) -> np.ndarray:
    """Points whose ``voxel`` cell holds points of at least half of the frames (and of two): what does not move
    in front of a fixed scanner. Walkers cross a cell in a few frames; the reference saw through their cells at
    other times, so they would count as contradicted."""
    from lidar_fg.pipeline.basemap import voxel_keys

    n_frames = len(np.unique(frame_ids))
    if n_frames < 2:
        return np.ones(len(points), bool)
    keys, inv = np.unique(voxel_keys(points, voxel), return_inverse=True)
    pairs = np.unique(np.stack([inv.ravel(), frame_ids]), axis=1)  # (cell, frame) pairs
    frames_per_cell = np.bincount(pairs[0], minlength=len(keys))
    return frames_per_cell[inv.ravel()] >= max(2, int(np.ceil(n_frames / 2)))


def _occupancy(xy: np.ndarray, lo: np.ndarray, cell: float, shape: tuple[int, int]) -> np.ndarray:
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    G = np.zeros(shape, np.float32)
    G[ij[ok, 0], ij[ok, 1]] = 1.0
    return G


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _distinct(T: np.ndarray, others: list[np.ndarray], dist: float, yaw_deg: float) -> bool:
    for U in others:
        dyaw = np.degrees(abs(np.angle(np.exp(1j * (np.arctan2(T[1, 0], T[0, 0]) - np.arctan2(U[1, 0], U[0, 0]))))))
        if np.linalg.norm(T[:2, 3] - U[:2, 3]) <= dist and dyaw <= yaw_deg:
            return False
    return True


def bev_hypotheses(
    source_level: np.ndarray, target_map: np.ndarray, cfg: LocateConfig
) -> list[tuple[float, float, np.ndarray]]:
    """4-DoF (yaw, x, y) hypotheses by exhaustive yaw search: for every ``yaw_step_deg`` the bird's-eye
    occupancy of the source's above-ground structure is cross-correlated (FFT) with the map's (dilated by
    ``bev_dilate`` cells). Returns ``(score, yaw, xy)``, score = share of source cells landing on map
    structure, best first, distinct (non-maximum suppressed over ``distinct_distance`` / ``distinct_yaw_deg``)."""
    from scipy import fft, ndimage

    src = _structure(source_level, cfg)[:, :2]
    dst = _structure(target_map, cfg)[:, :2]
    if len(src) < 10 or len(dst) < 10:
        return []
    cell = cfg.bev_cell
    r = float(np.linalg.norm(src, axis=1).max()) + cell
    lo, hi = dst.min(axis=0), dst.max(axis=0)
    # translations t with the source's reach (r) overlapping the map's structure: lo - r .. hi + r. The correlation
    # is circular, so the map grid is padded by the source grid's width (2 r) on both sides: a target standing
    # outside the box of the map's structure (south of it all) was otherwise found one grid period away (62 m)
    shape = tuple(fft.next_fast_len(int(np.ceil(x / cell)) + 2, real=True) for x in hi - lo + 4 * r)
    origin = lo - 2 * r  # map grid origin; the source grid is centred on the source origin at (-r, -r)
    u_max = np.ceil((hi - lo + 2 * r) / cell).astype(np.int64)  # shifts beyond: no overlap, or wrapped
    M = _occupancy(dst, origin, cell, shape)
    if cfg.bev_dilate > 0:
        M = ndimage.binary_dilation(M, iterations=cfg.bev_dilate).astype(np.float32)
    FM = fft.rfft2(M, workers=cfg.workers)
    raw: list[tuple[float, float, np.ndarray]] = []
    nms = max(1, int(round(cfg.distinct_distance / cell)))
    for yaw in np.radians(np.arange(0.0, 360.0, cfg.yaw_step_deg)):
        xy = src @ _rot_z(yaw)[:2, :2].T
        S = _occupancy(xy, np.array([-r, -r]), cell, shape)
        n = float(S.sum())
        C = fft.irfft2(FM * np.conj(fft.rfft2(S, workers=cfg.workers)), s=shape, workers=cfg.workers)
        C[u_max[0] + 1 :, :] = 0.0
        C[:, u_max[1] + 1 :] = 0.0
        # C[u, v] = sum_ij M[i + u, j + v] S[i, j]: a source cell at (-r + i cell) lands on map cell i + u
        flat = np.argpartition(C.ravel(), -cfg.peaks_per_yaw * 16)[-cfg.peaks_per_yaw * 16 :]
        picked: list[np.ndarray] = []
        for f in flat[np.argsort(-C.ravel()[flat])]:  # greedy non-maximum suppression over the shift
            uv = np.array(np.unravel_index(f, shape))
            if any(np.abs(uv - q).max() <= nms for q in picked):
                continue
            picked.append(uv)
            raw.append((float(C.flat[f]) / n, float(yaw), origin + uv * cell + r))
            if len(picked) >= cfg.peaks_per_yaw:
                break
    raw.sort(key=lambda h: -h[0])
    out: list[tuple[float, float, np.ndarray]] = []
    kept: list[np.ndarray] = []
    for score, yaw, t in raw:
        T = make_T(_rot_z(yaw), [t[0], t[1], 0.0])
        if _distinct(T, kept, cfg.distinct_distance, cfg.distinct_yaw_deg):
            out.append((score, yaw, t))
            kept.append(T)
    return out


def _ground_z(source_level: np.ndarray, target_map: np.ndarray, T: np.ndarray, cfg: LocateConfig) -> float:
    """Height offset at a (yaw, x, y) hypothesis: median difference of the lowest points of the cells both see."""

    def lowest(p):
        keys = np.floor(p[:, :2] / cfg.ground_cell).astype(np.int64)
        order = np.lexsort((p[:, 2], keys[:, 1], keys[:, 0]))
        k = keys[order]
        first = np.r_[True, np.any(k[1:] != k[:-1], axis=1)]
        return {tuple(a): z for a, z in zip(k[first].tolist(), p[order][first, 2], strict=True)}

    a = lowest(source_level @ T[:3, :3].T + T[:3, 3])
    b = lowest(target_map)
    d = [b[k] - z for k, z in a.items() if k in b]
    return float(np.median(d)) if d else 0.0


def global_registration(source_level: np.ndarray, target_map: np.ndarray, cfg: LocateConfig,
                        free_keys: np.ndarray | None = None,
                        source_frames: np.ndarray | None = None) -> GlobalRegistration:
    """Coarse-to-fine ``T_map_level`` of a levelled source against a gravity-aligned map.

    ``cfg.method == "bev"`` (default): both clouds are levelled, so the search is over yaw and translation.
    :func:`bev_hypotheses` gives the best ``hypotheses`` distinct (yaw, x, y), the height comes from the
    ground, each is refined by 6-DoF G-ICP (``refine_distances``, coarse to fine) and re-scored by the share
    of source points within ``score_distance`` of the map. ``free_keys`` (sorted ``free_voxel`` keys the
    reference saw through, :func:`~lidar_fg.pipeline.basemap.reference_free_space`): a hypothesis that puts more
    than ``max_contradicted`` of the source's structure there is contradicted, and ranks after every one that is
    not; ``source_frames`` (per source point, the frame it came from) restricts that check to structure seen in at
    least half of the frames (not the walkers). The best wins; the result is ``ambiguous`` when a distinct,
    uncontradicted runner-up scores alike.
    ``"fpfh_ransac"``: Open3D FPFH + RANSAC refined by point-to-plane ICP (6-DoF, one hypothesis; flips
    ~180 deg in the near-symmetric playground).
    """
    import time

    t0 = time.perf_counter()
    if cfg.method not in ("bev", "fpfh_ransac"):
        raise ValueError(f"LocateConfig.method must be bev or fpfh_ransac, got {cfg.method!r}")
    from scipy.spatial import cKDTree

    from lidar_fg.pipeline.basemap import in_keys, voxel_keys
    from lidar_fg.registration import RegistrationConfig, prepare, register

    is_structure = _structure_mask(source_level, cfg)
    structure = source_level[is_structure]
    fixed = structure
    if source_frames is not None:
        fixed = structure[_persistent(structure, np.asarray(source_frames)[is_structure], cfg.free_voxel)]

    def contradicted(T: np.ndarray) -> float:
        if free_keys is None or len(fixed) < 10:
            return float("nan")
        return float(in_keys(voxel_keys(fixed @ T[:3, :3].T + T[:3, 3], cfg.free_voxel), free_keys).mean())

    if cfg.method == "fpfh_ransac":
        T, fit = _fpfh_ransac(source_level, target_map, cfg)
        c = contradicted(T)
        return GlobalRegistration(T, fit, fit, False, 0.0, [(fit, T)], "fpfh_ransac", time.perf_counter() - t0,
                                  c, [c], cfg.max_contradicted, cfg.min_score)

    coarse = RegistrationConfig(voxel_size=cfg.hypothesis_voxel, num_threads=cfg.workers)
    fine = coarse.replace(voxel_size=cfg.refine_voxel)
    dst_c, src_c = prepare(target_map, coarse), prepare(source_level, coarse)
    tree = cKDTree(target_map)
    # re-scoring on structure: ground fits anywhere in a flat park
    probe = structure[voxel_downsample(structure, cfg.refine_voxel)] if len(structure) >= 10 else src_c.points

    def score(T: np.ndarray) -> float:
        d, _ = tree.query(probe @ T[:3, :3].T + T[:3, 3], distance_upper_bound=cfg.score_distance)
        return float(np.isfinite(d).mean())

    refined: list[tuple[float, np.ndarray]] = []
    for _, yaw, xy in bev_hypotheses(source_level, target_map, cfg)[: cfg.hypotheses]:
        T = make_T(_rot_z(yaw), [xy[0], xy[1], 0.0])
        T[2, 3] = _ground_z(src_c.points, dst_c.points, T, cfg)
        for dist in cfg.hypothesis_distances:
            T = register(dst_c, src_c, T, coarse.replace(max_correspondence_distance=dist)).T_target_source
        refined.append((score(T), T))
    if not refined:
        T, fit = _fpfh_ransac(source_level, target_map, cfg)
        c = contradicted(T)
        return GlobalRegistration(T, fit, fit, True, 1.0, [(fit, T)], "fpfh_ransac", time.perf_counter() - t0,
                                  c, [c], cfg.max_contradicted, cfg.min_score)
    scored = [(s, T, contradicted(T)) for s, T in refined]
    # ranked by the structure the map explains minus the structure the reference contradicts (NaN: not checked)
    scored.sort(key=lambda h: -(h[0] - np.nan_to_num(h[2])))
    best_fit, best_T, _ = scored[0]
    rivals = [f for f, T, c in scored[1:] if not c > cfg.max_contradicted
              and _distinct(T, [best_T], cfg.distinct_distance, cfg.distinct_yaw_deg)]
    ratio = max(rivals) / best_fit if rivals and best_fit > 0 else 0.0
    dst, src = prepare(target_map, fine), prepare(source_level, fine)
    for dist in cfg.refine_distances:
        best_T = register(dst, src, best_T, fine.replace(max_correspondence_distance=dist)).T_target_source
    d, _ = tree.query(src.points @ best_T[:3, :3].T + best_T[:3, 3], distance_upper_bound=cfg.score_distance)
    return GlobalRegistration(
        best_T,
        float(np.isfinite(d).mean()),
        score(best_T),
        bool(ratio >= cfg.ambiguity_ratio),
        float(ratio),
        [(f, T) for f, T, _ in scored],
        "bev",
        time.perf_counter() - t0,
        contradicted(best_T),
        [c for _, _, c in scored],
        cfg.max_contradicted,
        cfg.min_score,
    )


def _fpfh_ransac(source_level: np.ndarray, target_map: np.ndarray, cfg: LocateConfig) -> tuple[np.ndarray, float]:
    """Open3D FPFH + RANSAC refined with point-to-plane ICP; returns (T, fitness)."""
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
