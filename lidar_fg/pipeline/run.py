"""Paper stages a-c over a dataset: the reference model (base map, moving objects, tracks, cleaned map)
and the target's initial poses.

    ref = build_reference_models(dataset.references, cfg)        # a. + b. + c. on the reference side(s)
    init = initialise_target(ref, dataset.target, cfg)           # a. + b. (rig, initial pose) on the target side
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from lidar_fg.arrays import unique_keys
from lidar_fg.config import Config
from lidar_fg.errors import InputError
from lidar_fg.geometry import transform_points
from lidar_fg.pipeline.basemap import BaseMap, BaseMapBuilder, BaseMapConfig, reference_free_space
from lidar_fg.pipeline.clean import CleanConfig, Plane, Region, common_region, fill_ground, fit_planes
from lidar_fg.pipeline.locate import (
    GlobalRegistration,
    LocateConfig,
    RigObservation,
    global_registration,
    identify_rig,
    pose_from_gnss_ahrs,
)
from lidar_fg.pipeline.motion import Cluster, MotionConfig, ObjectTracker, Track, detect_objects
from lidar_fg.pipeline.preprocess import (
    PreparedFrame,
    PreprocessConfig,
    map_origin,
    preprocess_reference,
    preprocess_target,
)
from lidar_fg.progress import progress as progress_bar
from lidar_fg.timing import Timings
from lidar_fg.types import GnssSeries, Recording

log = logging.getLogger(__name__)
#: a base map with fewer static points than this is too thin to register target frames against (a warning)
THIN_BASEMAP_POINTS = 3000


@dataclass
class PipelineConfig(Config):
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    basemap: BaseMapConfig = field(default_factory=BaseMapConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    locate: LocateConfig = field(default_factory=LocateConfig)
    clean: CleanConfig = field(default_factory=CleanConfig)
    basemap_max_frames: int = 0  # reference frames used for the base map (0: all)
    global_reg_frames: int = 10  # levelled target frames accumulated for global registration (no pose data)
    moving_m: float = 0.5  # m: a target without pose data whose odometry moves more over those frames is moving
    # (a fixed target's odometry drifts among walkers: up to 0.29 m over 10 frames on playground development seeds)


@dataclass
class ReferenceModel:
    """What the trusted reference gives: its frames in the map frame, the base map and the moving objects."""

    T_map_world: np.ndarray
    T_map_sensor: np.ndarray
    frames: list[PreparedFrame]
    times: np.ndarray  # reference-clock time of each frame's stamp
    basemap: BaseMap
    moving: list[np.ndarray]  # per frame: moving mask over the prepared points
    clusters: list[list[Cluster]]
    tracks: list[Track]
    planes: list[Plane]
    ground_fill: np.ndarray  # ground points added where the reference left gaps
    timings: Timings
    name: str = "reference"
    # the dataset's other references, built in this model's map frame (:func:`build_reference_models`): their
    # static maps join this one's for registration, their sweeps give time matches where they see the target
    neighbours: list[ReferenceModel] = field(default_factory=list)

    @property
    def own_map_points(self) -> np.ndarray:
        """This reference's static map: base-map voxel centroids plus the filled ground."""
        return np.vstack([self.basemap.points, self.ground_fill])

    @property
    def map_points(self) -> np.ndarray:
        """Static map for registration: this reference's and its neighbours' (one map frame)."""
        return np.vstack([self.own_map_points] + [n.own_map_points for n in self.neighbours])

    @property
    def reach(self) -> float:
        """m, the farthest point of this reference's base map from its origin (0 without a base map)."""
        pts = self.basemap.points
        return float(np.max(np.linalg.norm(pts - self.T_map_sensor[:3, 3], axis=1))) if len(pts) else 0.0

    @property
    def all_references(self) -> list[ReferenceModel]:
        """This model and its neighbours."""
        return [self, *self.neighbours]


@dataclass
class TargetInit:
    """Initial target poses (map frame) and how they were obtained."""

    T_map_sensor: np.ndarray  # (K, 4, 4), one per target frame
    method: str  # "gnss_ahrs" | "given" | "global_registration"
    rig: RigObservation | None = None
    fitness: float = float("nan")
    region: Region | None = None
    timings: Timings = field(default_factory=Timings)
    global_registration: GlobalRegistration | None = None  # fixed targets: hypotheses, score, ambiguity
    neighbour_rigs: list[RigObservation | None] = field(default_factory=list)  # the rig as each neighbour sees it
    moving: bool = False  # no pose data and moving (its own odometry over the first global_reg_frames)

    @property
    def pose_problem(self) -> str:
        """Why the initial pose is not verified (a global registration the reference contradicts, or an ambiguous
        one); "" when it is or when it came from navigation or ``scanner.json``."""
        reg = self.global_registration
        return "" if reg is None or reg.verified else f"initial pose from global registration not verified: " \
            f"{reg.describe()}"

    @property
    def rig_sightings(self) -> list[Cluster]:
        """The rig's clusters as every reference saw it (reference-clock times, one map frame)."""
        return [c for r in [self.rig, *self.neighbour_rigs] if r is not None for c in r.clusters]


def build_reference_models(refs: list[Recording], cfg: PipelineConfig | None = None,
                           progress: bool = False) -> ReferenceModel:
    """Stages a-c on every reference, all in the first one's map frame: the first's model with the others as
    its :attr:`~ReferenceModel.neighbours`."""
    if not refs:
        raise InputError("dataset has no reference scanner")
    first = build_reference_model(refs[0], cfg, progress)
    first.neighbours = [build_reference_model(r, cfg, progress, T_map_world=first.T_map_world) for r in refs[1:]]
    return first


def build_reference_model(ref: Recording, cfg: PipelineConfig | None = None, progress: bool = False,
                          T_map_world: np.ndarray | None = None) -> ReferenceModel:
    """Stages a-c on the reference: preprocess every frame, build the base map, detect and track moving
    objects, fit ground and wall planes and fill ground gaps. ``T_map_world``: the map frame (default: the
    world shifted to the reference's rounded position, :func:`map_origin`)."""
    cfg = cfg or PipelineConfig()
    if not ref.info.is_reference or ref.info.T_world_sensor is None:
        raise InputError(f"scanner '{ref.name}' is not a surveyed reference")
    timings = Timings()
    T_map_world = map_origin(ref.info.T_world_sensor) if T_map_world is None else np.asarray(T_map_world, float)
    T_map_sensor = T_map_world @ ref.info.T_world_sensor
    origin = T_map_sensor[:3, 3]
    frames, times = [], ref.stamps.copy()  # reference clock = GNSS time: stamps are true times
    for frame in progress_bar(ref, len(ref), "reference: preprocess", progress, leave=False):
        with timings.timer("preprocess.reference"):
            frames.append(preprocess_reference(frame, T_map_sensor, cfg.preprocess))
    n_map = len(frames) if cfg.basemap_max_frames <= 0 else min(cfg.basemap_max_frames, len(frames))
    with timings.timer("basemap.build"):
        builder = BaseMapBuilder(cfg.basemap)
        for p, t in zip(frames[:n_map], times[:n_map], strict=True):
            builder.add(p.points, t, origin=origin)
        basemap = builder.build()
    if len(basemap.points) < THIN_BASEMAP_POINTS:
        log.warning("reference '%s': the base map has only %d static points (%g m voxels, from %d sweeps); target "
                    "frames will register poorly against it and may all come out unverifiable. Is the reference's "
                    "view blocked, its recording too short, or its T_world_sensor wrong?",
                    ref.name, len(basemap.points), cfg.basemap.voxel_size, n_map)
    tracker = ObjectTracker(cfg.motion)
    moving, clusters = [], []
    for k, (p, t) in enumerate(
        progress_bar(zip(frames, times, strict=True), len(frames), "reference: motion", progress, leave=False)
    ):
        with timings.timer("locate.motion"):
            point_t = t + p.t if p.t is not None else None
            mv, cl = detect_objects(p.points, basemap, k, t, cfg.motion, point_times=point_t, origin=origin)
            tracker.update(cl, t)
        moving.append(mv)
        clusters.append(cl)
    with timings.timer("clean.planes_and_fill"):
        planes = fit_planes(basemap.points, cfg.clean)
        ground_idx = np.concatenate([p.index for p in planes if p.kind == "ground"] or [np.zeros(0, np.int64)])
        fill = fill_ground(basemap.points[ground_idx], cfg.clean)
    n_moving = sum(int(np.count_nonzero(m)) for m in moving)
    log.info("reference '%s': %d sweeps; base map %d static voxels of %g m from %d windows; %d moving points in %d "
             "clusters, %d tracks; %d planes, %d ground points filled; %.1f s", ref.name, len(frames), len(basemap),
             cfg.basemap.voxel_size, basemap.n_windows, n_moving, sum(len(c) for c in clusters), len(tracker.tracks),
             len(planes), len(fill), sum(v["total_ms"] for v in timings.summary().values()) / 1e3)
    return ReferenceModel(
        T_map_world, T_map_sensor, frames, times, basemap, moving, clusters, tracker.tracks, planes, fill, timings,
        name=ref.name,
    )


def odometry(tgt: Recording, n: int, cfg: PipelineConfig) -> np.ndarray:
    """``T_first_k`` (n, 4, 4) of the first ``n`` target frames by frame-to-frame G-ICP (constant-velocity start);
    a frame that does not register keeps its predecessor's pose. Fixed targets: identities to the registration's
    noise (millimetres)."""
    from lidar_fg.registration import RegistrationConfig, prepare, register

    rcfg = RegistrationConfig(voxel_size=cfg.locate.refine_voxel, max_correspondence_distance=1.0)
    T_first = np.tile(np.eye(4), (max(n, 1), 1, 1))
    step = np.eye(4)
    prev = prepare(tgt[0].points[preprocess_target(tgt[0], cfg.preprocess, level=False).index], rcfg)
    for k in range(1, n):
        f = tgt[k]
        cur = prepare(f.points[preprocess_target(f, cfg.preprocess, level=False).index], rcfg)
        res = register(prev, cur, step, rcfg)
        step = res.T_target_source if res.ok else np.eye(4)
        T_first[k] = T_first[k - 1] @ step
        prev = cur
    return T_first


def free_space(ref: ReferenceModel, cfg: LocateConfig) -> np.ndarray:
    """Sorted ``cfg.free_voxel`` keys every reference of ``ref`` saw through (``free_sweeps`` sweeps each, spread
    over its recording), minus the cells of the static map: where a correctly placed target has no structure."""
    rng = np.random.default_rng(cfg.seed)
    keys = []
    for m in ref.all_references:
        step = max(1, len(m.frames) // max(cfg.free_sweeps, 1))
        sweeps = [f.points for f in m.frames[::step][: cfg.free_sweeps]]
        keys.append(reference_free_space(sweeps, m.T_map_sensor[:3, 3], ref.map_points, cfg.free_voxel,
                                         cfg.free_max_rays, rng))
    return unique_keys(np.concatenate(keys)) if keys else np.zeros(0, np.int64)


def gnss_in_map(gnss: GnssSeries, T_map_world: np.ndarray) -> GnssSeries:
    return GnssSeries(gnss.t, transform_points(T_map_world, gnss.xyz), gnss.sigma)


def initialise_target(
    ref: ReferenceModel, tgt: Recording, cfg: PipelineConfig | None = None, progress: bool = False
) -> TargetInit:
    """Initial ``T_map_sensor`` for every target frame: from GNSS + AHRS (with the rig identified among the
    reference's moving objects), from a given pose, or from global registration against the base map."""
    cfg = cfg or PipelineConfig()
    timings = Timings()
    K = len(tgt)
    if tgt.gnss is not None and len(tgt.gnss) >= 2:
        with timings.timer("locate.rig"):
            gnss_map = gnss_in_map(tgt.gnss, ref.T_map_world)
            rig = identify_rig(ref.tracks, gnss_map, cfg.locate)
            others = [identify_rig(n.tracks, gnss_map, cfg.locate) for n in ref.neighbours]
        poses = np.stack([pose_from_gnss_ahrs(s, 0.0, gnss_map, tgt.ahrs, tgt.info.gnss_lever_arm) for s in tgt.stamps])
        init = TargetInit(poses, "gnss_ahrs", rig=rig, timings=timings, neighbour_rigs=others)
    elif tgt.info.T_world_sensor is not None:
        init = TargetInit(np.tile(ref.T_map_world @ tgt.info.T_world_sensor, (K, 1, 1)), "given", timings=timings)
    else:
        with timings.timer("locate.global_registration"):
            n = min(cfg.global_reg_frames, K)
            first = preprocess_target(tgt[0], cfg.preprocess)
            T_first = odometry(tgt, n, cfg)  # (n, 4, 4) T_first_k
            moved = float(np.max(np.linalg.norm(T_first[:, :3, 3], axis=1)))
            if moved <= cfg.moving_m:  # a fixed target: its frames share one pose (its odometry's drift made
                T_first[:] = np.eye(4)  # playground development seed 5 start 0.14 m off, not 0.01)
            acc = [first.points]
            for k in range(1, n):  # in the first frame's levelling, moved by the target's own odometry
                f = tgt[k]
                acc.append(transform_points(first.T_out_sensor @ T_first[k],
                                            f.points[preprocess_target(f, cfg.preprocess, level=False).index]))
            frame_ids = np.repeat(np.arange(len(acc)), [len(a) for a in acc])
            reg = global_registration(np.vstack(acc), ref.map_points, cfg.locate, free_space(ref, cfg.locate),
                                      frame_ids)
        T = reg.T_map_level @ first.T_out_sensor
        poses = np.tile(T, (K, 1, 1))
        poses[:n] = T @ T_first
        # a moving target's later frames start from its last accumulated pose. Chaining them from their registered
        # predecessors' motion was tried: on randomised seed 1001 (a car, 11 m in 39 frames) it lost the map from
        # frame 21 (35 m off) where these starts gave 0.09 m median, 0.18 m worst (development seed 314: 0.26 vs 0.03 m)
        poses[n:] = poses[n - 1]
        init = TargetInit(poses, "global_registration", fitness=reg.fitness, timings=timings, global_registration=reg,
                          moving=moved > cfg.moving_m)
        if init.moving:
            log.info("target '%s' has no navigation and moves (%.1f m over its first %d frames): its frames are "
                     "accumulated by their own odometry for the global registration", tgt.name, moved, n)
        if not reg.verified:  # contradicted by the reference's free space, or a distinct runner-up scored alike
            log.warning("target '%s': %s; its poses are a guess (pose sigma widened, frames unverifiable)", tgt.name,
                        init.pose_problem)
    with timings.timer("clean.region"):
        f0 = tgt[0]
        init.region = common_region(ref.basemap.points, transform_points(init.T_map_sensor[0], f0.points), cfg.clean)
    how = {"gnss_ahrs": "GNSS and AHRS at the raw stamps", "given": "the fixed pose in scanner.json",
           "global_registration": f"global registration against the base map (fitness {init.fitness:.2f})"}
    log.info("target '%s': %d frames; initial poses from %s%s", tgt.name, K, how.get(init.method, init.method),
             "" if not init.rig_sightings else f"; its rig seen by the references {len(init.rig_sightings)} times")
    return init
