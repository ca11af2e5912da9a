"""``lidar-fg sync``: the whole pipeline over a dataset, offline (batch smoother) or online (iSAM2), with
the factor-graph method (``fg``) or the paper's discrete assignment (``paper``) through the same outputs.

    run = synchronise(load_dataset("ds"), mode="offline", method="fg")
    write_outputs("out", run)            # sync.csv, trajectory.tum, summary.json, config.json

Per target frame (the core loop of :meth:`OnlineStream.push`, which reads like the algorithm):
predict the clock -> register against the base map -> register against the previous frame ->
time similarity in the predicted window -> one iSAM2 update -> one output row.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.config import Config
from lidar_fg.errors import InputError
from lidar_fg.estimation import (
    FrameEstimate,
    FrameMeasurements,
    Navigation,
    OnlineConfig,
    OnlineSynchronizer,
    Smoother,
    SmootherConfig,
)
from lidar_fg.estimation.coupling import CoarseOffset, coarse_offset, placement
from lidar_fg.estimation.estimate import with_unverified_pose
from lidar_fg.estimation.factors import FactorConfig
from lidar_fg.geometry import invert
from lidar_fg.guarantee import (
    OffsetLikelihood,
    SequenceResult,
    SimilarityConfig,
    TargetPose,
    prepare_map,
    register_relative,
    register_target_frame,
    run_sequence,
)
from lidar_fg.guarantee.deskew import predict_next
from lidar_fg.guarantee.position import basin_corrected
from lidar_fg.guarantee.references import time_similarity
from lidar_fg.io.dataset import Dataset
from lidar_fg.io.outputs import SyncRow, write_summary, write_sync_csv, write_trajectory_tum
from lidar_fg.io.paths import check_output, mark_output
from lidar_fg.io.tables import save_npz
from lidar_fg.pipeline.locate import pose_from_gnss_ahrs
from lidar_fg.pipeline.run import (
    PipelineConfig,
    ReferenceModel,
    TargetInit,
    build_reference_models,
    gnss_in_map,
    initialise_target,
)
from lidar_fg.progress import progress as progress_bar
from lidar_fg.timing import Timings
from lidar_fg.types import FrameStatus, Recording

log = logging.getLogger(__name__)

MODES = ("offline", "online")
METHODS = ("fg", "paper")
FRAME_PERIOD = 0.1


@dataclass
class SyncConfig(Config):
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    similarity: SimilarityConfig = field(default_factory=SimilarityConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    variant: str = "continuous"  # time-similarity variant the fg method uses ("frame" | "continuous")
    rig_sigma: float = 0.15  # m, horizontal sigma of a rig centroid seen by the reference
    # G-ICP information divided by these before it enters the graph (RegistrationConfig.inflation stays 1: its Hessian
    # assumes independent point residuals; the real map/odometry errors are systematic: deck slope, unmapped structure,
    # deskew, and the map errors are correlated over frames). Fitted on rooftop seed 1 only (lidar_fg/bench/seeds.py
    # FITTED), 40 frames (`python scripts/calibrate_sync.py DATASET`, docs/sync.md): inflation = mean NEES per dof of
    # the raw registration against truth x its integrated autocorrelation time in frames: map 929 x 5.3 = 4900, odometry
    # 413 x 1.4 = 570. Offline fg on that seed, before -> after (with sigma_scale and GNSS inflation): pose NEES per dof
    # 4873 -> 5.4, offset NEES 6.97 -> 0.41, position RMSE 11.8 -> 3.4 cm. Validation seeds in docs/sync.md (the raw
    # NEES ranges 50-16,000 across scenarios: one scalar cannot be honest everywhere).
    map_inflation: float = 4900.0
    odom_inflation: float = 570.0
    # a navigated moving target's registration starts from GNSS at the offset where its frames, placed by GNSS and
    # AHRS alone, best fit the static map (estimation.coupling.coarse_offset): offline once over the recording, online
    # per frame while the clock's predicted sigma exceeds coarse_above_sigma_s
    coarse_offset: bool = True
    coarse_step_s: float = 0.02
    coarse_above_sigma_s: float = 0.05
    # offline, a navigated moving target's frames are registered again from GNSS at their smoothed time when that
    # moves some frame's starting pose by more than this (m): one offset for the whole recording starts the frames
    # after an NTP step speed x step away (1.4 m for 200 ms at 7 m/s), where G-ICP along a street converges short
    # and biases the clock (20 ms, street dev seed 7); 0: never
    second_pass_m: float = 0.3
    fused_placement: bool = False  # without probes, place a navigated frame for each candidate offset at the fusion
    # of its registration and GNSS at that time (estimation.coupling.fused_placement)
    basin_correction: bool = True  # a probed registration (similarity.pose.probe_m > 0) enters the graph corrected
    # for the start it kept (guarantee.position.basin_corrected): shifted and its information scaled along each probe

    choices = {"variant": ("frame", "continuous")}


@dataclass
class SyncRun:
    """Everything a sync run produced; ``rows`` has exactly one row per target frame."""

    dataset: Dataset
    mode: str
    method: str
    cfg: SyncConfig
    rows: list[SyncRow]
    origin_world: np.ndarray
    timings: Timings
    pose_covariance: np.ndarray  # (K, 6, 6) [rot, trans] per frame, NaN where not estimated
    info: dict = field(default_factory=dict)
    estimates: list[FrameEstimate] = field(default_factory=list, repr=False)
    reference: ReferenceModel | None = field(default=None, repr=False)  # stages a-c on the reference
    sequence: SequenceResult | None = field(default=None, repr=False)  # stage d per frame (fg method)
    target_init: TargetInit | None = field(default=None, repr=False)  # initial poses, rig sightings
    time_reference: list[str] = field(default_factory=list, repr=False)  # per frame: the reference whose sweeps
    # gave its informative time match ("" for none; guarantee.references with several references)

    def summary(self) -> dict:
        status = [r.status for r in self.rows]
        per_frame = {k: v for k, v in self.timings.summary().items() if v["n"] >= len(self.rows) // 2}
        return {
            "dataset": str(self.dataset.root),
            "target": self.dataset.target.name,
            "mode": self.mode,
            "method": self.method,
            "target_frames": len(self.rows),
            "status_counts": {s.value: status.count(s.value) for s in FrameStatus},
            "timings_ms": self.timings.summary(),
            "per_frame_stages_ms": per_frame,
            **self.info,
        }


# ------------------------------------------------------------------------------------------------ helpers
#: a recording's median stamp spacing this many times off its rate_hz: the stamps are not nanoseconds
STAMP_UNIT_FACTOR = 10.0
#: GNSS fixes whose median lies farther than this from the reference (m) cannot be the rig it sees
GNSS_MAX_DISTANCE_M = 10_000.0


def check_inputs(ds: Dataset, warn: bool = True) -> dict:
    """Checks before any heavy work: frames present, stamps in nanoseconds (spacing against ``rate_hz``);
    warnings for what runs but deserves a look (target stamps outside the references' time span; GNSS far from
    every reference; ``warn`` False: not logged, a caller said them already). Returns the time spans and their
    overlap (``summary.json``: ``"inputs"``)."""
    refs, tgt = ds.references, ds.target
    for rec in (*refs, tgt):
        if not len(rec):
            raise InputError(f"{rec.info.role} scanner '{rec.name}' has no frames", rec.where)
        if len(rec) >= 3:
            spacing_s = float(np.median(np.diff(rec.stamps_ns))) * 1e-9
            expected_s = 1.0 / rec.info.rate_hz
            if not expected_s / STAMP_UNIT_FACTOR <= spacing_s <= expected_s * STAMP_UNIT_FACTOR:
                raise InputError(
                    f"{rec.info.role} scanner '{rec.name}': frames are {spacing_s:.3g} s apart (median of the "
                    f"file-name stamps) but rate_hz is {rec.info.rate_hz:g} ({expected_s:.3g} s): file names must be "
                    "stamps in integer nanoseconds (or rate_hz is wrong)", rec.where)
    say = log.warning if warn else log.debug
    if len(refs) > 1 and warn:
        log.info("%d reference scanners in %s: all in the map frame of the first, '%s'; each target frame is timed "
                 "by the reference that sees it best", len(refs), ds.root, refs[0].name)
    t_ref = np.concatenate([r.stamps_ns for r in refs]) * 1e-9
    t_ref0, t_ref1 = float(t_ref.min()), float(t_ref.max())
    t_tgt = tgt.stamps_ns * 1e-9
    margin = 1.0  # s: the clock-offset prior's range and more
    inside = float(np.mean((t_tgt >= t_ref0 - margin) & (t_tgt <= t_ref1 + margin)))
    if inside < 0.5:
        say("only %.0f %% of the target's frames lie within the reference's time span (%.3f-%.3f s, +-%g s): "
            "frames outside it are unverifiable", 100 * inside, t_ref0, t_ref1, margin)
    report = {"reference_span_s": [t_ref0, t_ref1], "target_span_s": [float(t_tgt[0]), float(t_tgt[-1])],
              "target_frames_within_reference_span": inside, "span_margin_s": margin,
              "references": len(refs), "targets": len(ds.targets)}
    placed = [r for r in refs if r.info.T_world_sensor is not None]
    if tgt.gnss is not None and len(tgt.gnss) and placed:
        dist = {r.name: float(np.median(np.linalg.norm(tgt.gnss.xyz - r.info.T_world_sensor[:3, 3], axis=1)))
                for r in placed}
        near = min(dist, key=dist.get)
        d = dist[near]
        if d > GNSS_MAX_DISTANCE_M:
            say("the target's GNSS fixes lie %.0f m (median) from the reference '%s'%s: wrong CRS or wrong "
                "fixes? Frames cannot be verified that far away", d, near, " (the nearest)" if len(placed) > 1 else "")
        report["gnss_median_distance_to_reference_m"] = d
    return report


def navigation(ds: Dataset, T_map_world: np.ndarray, target: Recording | None = None) -> Navigation:
    """The target's GNSS (in the map frame), lever arm and AHRS (``target``: another than the dataset's first)."""
    tgt = target if target is not None else ds.target
    lever = tgt.info.gnss_lever_arm if tgt.info.gnss_lever_arm is not None else np.zeros(3)
    gnss = gnss_in_map(tgt.gnss, T_map_world) if tgt.gnss is not None and len(tgt.gnss) >= 2 else None
    return Navigation(gnss=gnss, lever_arm_sensor=lever, ahrs=tgt.ahrs)


def _rig_observations(init, sigma: float) -> list[tuple[float, np.ndarray, float]]:
    """The rig's centroids as every reference saw it: (reference time, map-frame position, sigma)."""
    return [(float(c.t), np.asarray(c.centroid, float), sigma) for c in init.rig_sightings]


def _neighbour_rig_ids(init) -> list[list[int] | None]:
    return [None if r is None else r.track_ids for r in init.neighbour_rigs]


def _placer(nav: Navigation, factors: FactorConfig, cfg: SyncConfig):
    """Where each registered frame lies for a candidate offset (:func:`lidar_fg.estimation.coupling.placement`)."""
    return lambda pose: placement(pose, nav, factors, cfg.map_inflation, cfg.similarity.pose.max_retained,
                                  cfg.fused_placement)


#: a navigated target slower than this (m/s) is not probed: its pose hardly depends on the clock
PROBE_MIN_SPEED = 0.2


def _probe(nav: Navigation, init: TargetInit, t: float, cfg: SyncConfig) -> np.ndarray | None:
    """Basin probes (2, 3) (map frame, m) for a frame whose initial pose came from GNSS at time ``t``: along the
    horizontal GNSS velocity (where a clock error moves the start) and across it (where the time match of objects
    moving across is as sensitive; :func:`lidar_fg.guarantee.position.probe_basin`)."""
    if init.method != "gnss_ahrs" or nav.track is None or cfg.similarity.pose.probe_m <= 0 or not nav.track.covers(t):
        return None
    v = nav.track.velocity(t)
    speed = float(np.linalg.norm(v[:2]))
    if speed < PROBE_MIN_SPEED:
        return None
    along = np.array([v[0], v[1], 0.0]) / speed
    probes = [along, np.array([-along[1], along[0], 0.0])] if cfg.similarity.pose.probe_across else [along]
    return np.stack(probes) * cfg.similarity.pose.probe_m


def _measurements(pose: TargetPose, rel, lik: OffsetLikelihood | None, cfg: SyncConfig) -> FrameMeasurements:
    m = FrameMeasurements(frame=pose.frame, stamp=pose.stamp, problem=pose.problem)
    if pose.result.ok:
        m.T_map_sensor, m.map_information = pose.T_map_sensor, pose.result.information / cfg.map_inflation
        if cfg.basin_correction:
            m.T_map_sensor, m.map_information = basin_corrected(pose, m.map_information,
                                                                cfg.similarity.pose.max_retained)
    if rel is not None and rel.ok:
        m.T_prev_curr, m.odom_information = rel.T_target_source, rel.information / cfg.odom_inflation
    if lik is not None and np.isfinite(lik.offset):
        m.offset_peak, m.offset_sigma = float(lik.offset), float(lik.sigma)
        m.offset_informative = bool(lik.informative)
        m.offset_on_edge = bool(lik.on_edge)
        m.offset_pose_gradient, m.offset_position = lik.pose_gradient, lik.position
    return m


# ------------------------------------------------------------------------------------------------ methods
def smooth_sequence(seq, stamps: np.ndarray, init, nav: Navigation, cfg: SyncConfig):
    """The batch smoother over stage d's output (``run_sequence``); also used by scripts/calibrate_sync.py."""
    liks = seq.likelihoods[cfg.variant]
    meas = [_measurements(p, r, lk, cfg) for p, r, lk in zip(seq.poses, seq.relative, liks, strict=True)]
    # attach each rig sighting to the frame nearest in time, using the time matches' consensus offset
    informative = [lk.offset for lk in liks if lk.informative and np.isfinite(lk.offset)]
    coarse = float(np.median(informative)) if informative else 0.0
    for t_c, c, s in _rig_observations(init, cfg.rig_sigma):
        k = int(np.argmin(np.abs(stamps + coarse - t_c)))
        if abs(stamps[k] + coarse - t_c) <= FRAME_PERIOD:
            meas[k].rig_observations.append((t_c, c, s))
    return Smoother(cfg.smoother, nav, initial_pose=init.T_map_sensor[0]).run(meas)


def _coarse_start(ref, frames, stamps, nav, init, window, cfg: SyncConfig, tree=None) -> CoarseOffset | None:
    """The map's coarse clock offset for a navigated moving target (:func:`coarse_offset`), or None."""
    if init.method != "gnss_ahrs" or nav.track is None or not cfg.coarse_offset:
        return None
    return coarse_offset(ref.map_points, frames, stamps, nav, window, cfg.coarse_step_s, tree=tree)


def _offline_fg(ds, ref, init, nav, cfg: SyncConfig, timings: Timings, progress: bool):
    tgt = ds.target
    T_init, coarse = init.T_map_sensor, None
    with timings.timer("offline.coarse_offset"):
        co = _coarse_start(ref, tgt, tgt.stamps, nav, init, (-cfg.similarity.time.window_s,
                                                             cfg.similarity.time.window_s), cfg)
    if co is not None and np.isfinite(co.offset):
        coarse = co.offset
        T_init = np.stack([pose_from_gnss_ahrs(s, coarse, nav.gnss, nav.ahrs, nav.lever_arm_sensor)
                           for s in tgt.stamps])
        log.info("coarse offset from the static map: %.3f s (contrast %.2f, %d frames); registration starts there",
                 coarse, co.contrast, len(co.frames))
    elif co is not None:
        log.info("coarse offset from the static map: no clear minimum (contrast %.2f); registration starts at the "
                 "raw stamps", co.contrast)
    offsets, second_pass = np.full(len(tgt), coarse or 0.0), 0
    for pass_no in range(2):  # the second pass only when the smoothed clock moves a start pose (second_pass_m)
        with timings.timer("offline.stage_d"):
            seq = run_sequence(
                ref,
                tgt,
                T_init,
                cfg.similarity,
                modes=(cfg.variant,),
                rig_track_ids=init.rig.track_ids if init.rig else None,
                neighbour_rig_ids=_neighbour_rig_ids(init),
                placement=_placer(nav, cfg.smoother.factors, cfg),
                probes=[_probe(nav, init, s + o, cfg) for s, o in zip(tgt.stamps, offsets, strict=True)],
                progress=progress,
            )
        with timings.timer("offline.smoother"):
            res = smooth_sequence(seq, tgt.stamps, init, nav, cfg)
        if pass_no == 1 or init.method != "gnss_ahrs" or nav.gnss is None or cfg.second_pass_m <= 0:
            break
        smoothed = np.array([e.offset if np.isfinite(e.offset) else o for e, o in zip(res.frames, offsets,
                                                                                        strict=True)])
        T_again = np.stack([pose_from_gnss_ahrs(s, o, nav.gnss, nav.ahrs, nav.lever_arm_sensor)
                            for s, o in zip(tgt.stamps, smoothed, strict=True)])
        moved = np.linalg.norm(T_again[:, :3, 3] - T_init[:, :3, 3], axis=1)
        if not np.any(moved > cfg.second_pass_m):
            break
        log.info("second registration pass: the smoothed clock moves %d frames' start poses by more than %.2f m "
                 "(up to %.2f m)", int(np.sum(moved > cfg.second_pass_m)), cfg.second_pass_m, float(moved.max()))
        T_init, offsets, second_pass = T_again, smoothed, int(np.sum(moved > cfg.second_pass_m))
    liks = seq.likelihoods[cfg.variant]
    for k, name in [
        ("registration", "registration"),
        ("relative", "relative"),
        (f"similarity.{cfg.variant}", "similarity"),
    ]:
        for s in seq.timings.get(k, []):
            timings.add(f"frame.{name}", s)
    return res.frames, {
        "coarse_offset_s": coarse,
        "second_pass_frames": second_pass,  # frames whose start pose the smoothed clock moved (0: one pass)
        "similarity": [lk.contrast for lk in liks],
        "ntp_steps_detected": res.n_steps,
        "match_scale": res.match_scale,  # the time matches' a posteriori scale (>= 1; their sigmas were x this)
        "rig_offset_sensor": None if res.rig_offset_sensor is None else [float(x) for x in res.rig_offset_sensor],
        "sequence": seq,
    }


class OnlineStream:
    """The online loop, one target frame at a time: :meth:`push` takes a frame, returns its estimate.

    Per frame: predict the clock -> register against the base map (from GNSS at the predicted time, or the
    last motion) -> register against the previous frame -> time similarity in the predicted window -> one
    iSAM2 update. Built on stages a-c (``ref``, ``init``) and the target's navigation; used by
    ``synchronise(mode="online")`` and by live sources (:mod:`lidar_fg.live`). Frames must arrive in stamp order.

    ``keep_history`` keeps every frame's estimate, registered pose and likelihood (the batch driver's
    :meth:`close` hands them to the integrity tests); off, only the last two are kept and the persistence filter
    forgets frames it will not look at again, so memory stays flat over streams of hours.
    """

    def __init__(self, ref: ReferenceModel, init: TargetInit, nav: Navigation, cfg: SyncConfig,
                 timings: Timings | None = None, keep_history: bool = True):
        self.ref, self.init, self.nav, self.cfg = ref, init, nav, cfg
        self.timings = timings if timings is not None else Timings()
        self.sync = OnlineSynchronizer(cfg.online, nav, initial_pose=init.T_map_sensor[0])
        self.map_cloud = prepare_map(ref, cfg.similarity.pose)
        self.sim = time_similarity(ref, cfg.similarity.time, init.rig.track_ids if init.rig else None,
                                   _neighbour_rig_ids(init))
        self.place = _placer(nav, cfg.online.factors, cfg)
        self._rig_obs = sorted(_rig_observations(init, cfg.rig_sigma), key=lambda o: o[0])
        self._i_rig = 0
        self._map_tree: cKDTree | None = None  # the static map's KD-tree for the coarse offset, built on first use
        self._prev: TargetPose | None = None
        self.keep_history = keep_history
        n = None if keep_history else 2
        self.estimates: deque[FrameEstimate] = deque(maxlen=n)
        self.poses: deque[TargetPose] = deque(maxlen=n)
        self.relatives: deque = deque(maxlen=n)
        self.likelihoods: deque[OffsetLikelihood] = deque(maxlen=n)

    def push(self, frame) -> FrameEstimate:
        """One frame in (``frame.index`` is its position in the stream), its estimate out."""
        cfg, init, nav, timings = self.cfg, self.init, self.nav, self.timings
        t0 = time.perf_counter()
        pred = self.sync.predict(frame.stamp)
        while (self._i_rig < len(self._rig_obs)
               and self._rig_obs[self._i_rig][0] <= frame.stamp + pred.offset + FRAME_PERIOD):
            self.sync.push_reference(*self._rig_obs[self._i_rig])  # what the reference has seen up to this time
            self._i_rig += 1
        start = pred.offset
        # the clock is not known yet: where the map says it is (a navigated moving target only)
        if pred.sigma > cfg.coarse_above_sigma_s and init.method == "gnss_ahrs" and nav.track is not None:
            with timings.timer("frame.coarse_offset"):
                if self._map_tree is None:
                    self._map_tree = cKDTree(self.ref.map_points)
                co = _coarse_start(self.ref, [frame], [frame.stamp], nav, init, pred.window, cfg, self._map_tree)
            if co is not None and np.isfinite(co.offset):
                start = co.offset
        T_init, twist = _predicted_pose(frame.index, frame.stamp, start, self.estimates, init, nav)
        with timings.timer("frame.registration"):
            pose = register_target_frame(self.map_cloud, frame, T_init, cfg.similarity.pose, twist,
                                         _probe(nav, init, frame.stamp + start, cfg))
        rel = None
        if self._prev is not None and cfg.similarity.relative:
            with timings.timer("frame.relative"):
                rel = register_relative(self._prev, pose, cfg.similarity.pose)
        if self._prev is not None:
            self._prev.prepared = None  # used by this frame's relative registration: not kept per frame
        with timings.timer("frame.similarity"):
            self.sim.observe(pose)  # online the persistence filter sees only past frames
            if not self.keep_history:
                self.sim.forget_before(frame.index - cfg.similarity.time.persistence_frames)
            lik = self.sim.curve(pose, cfg.variant, window=pred.window, placement=self.place(pose))
        with timings.timer("frame.update"):
            est = checked_pose(self.sync.push_target(_measurements(pose, rel, lik, cfg)), init, self.ref, cfg)
        self.estimates.append(est)
        self.poses.append(pose)
        self.relatives.append(rel)
        self.likelihoods.append(lik)
        self._prev = pose
        timings.add("frame.total", time.perf_counter() - t0)
        return est

    def close(self) -> SequenceResult:
        """Release the last frame's G-ICP data; stage d's output over the stream."""
        if self._prev is not None:
            self._prev.prepared = None
        frames = np.array([p.frame for p in self.poses], dtype=np.int64)
        liks = {self.cfg.variant: list(self.likelihoods)}
        return SequenceResult(frames, list(self.poses), list(self.relatives), liks)


def checked_pose(est: FrameEstimate, init: TargetInit, ref: ReferenceModel, cfg: SyncConfig) -> FrameEstimate:
    """``est`` as it stands, or, when its pose rests on a global registration the reference does not verify
    (``init.pose_problem``), ``unverifiable`` with the pose covariance widened to the reference's reach and a free
    yaw, and a free attitude for a moving target (:func:`~lidar_fg.estimation.estimate.with_unverified_pose`)."""
    if not init.pose_problem:
        return est
    return with_unverified_pose(est, init.pose_problem, ref.reach, cfg.smoother.factors.prior_offset_sigma,
                                free_attitude=init.moving)


def _online_fg(ds, ref, init, nav, cfg: SyncConfig, timings: Timings, progress: bool):
    stream = OnlineStream(ref, init, nav, cfg, timings)
    for frame in progress_bar(ds.target, len(ds.target), "sync (online)", progress):
        stream.push(frame)
    seq = stream.close()
    sync = stream.sync
    return list(stream.estimates), {"similarity": [lk.contrast for lk in stream.likelihoods],
                              "online_restarts": sync.n_restarts, "ntp_steps_detected": sync.tracker.n_steps,
                              "match_scale": sync.tracker.match_scale, "sequence": seq}


def _predicted_pose(k, stamp, offset, estimates, init, nav) -> tuple[np.ndarray, np.ndarray | None]:
    """Initial pose for frame k: GNSS/AHRS at the predicted true time when the target has GNSS, else the
    previous estimate moved by the last motion; plus the body twist for deskewing."""
    T_next, twist = None, None
    if len(estimates) >= 2:
        a, b = estimates[-2], estimates[-1]
        T_next, twist = predict_next(a.T_map_sensor, b.T_map_sensor, max(b.stamp - a.stamp, 1e-3))
    if nav.gnss is not None and init.method == "gnss_ahrs":
        return pose_from_gnss_ahrs(stamp, offset, nav.gnss, nav.ahrs, nav.lever_arm_sensor), twist
    if T_next is not None:
        return T_next, twist
    if estimates:
        return estimates[-1].T_map_sensor, twist
    return init.T_map_sensor[k], twist


def _paper(ds, ref, init, nav, cfg: SyncConfig, timings: Timings, progress: bool):
    """The paper's method: each frame's pose from G-ICP against the map, its time from the reference frame
    with the smallest G-ICP RMSE (discrete; sigma = a frame period / sqrt(12), the quantisation)."""
    seq = run_sequence(ref, ds.target, init.T_map_sensor, cfg.similarity, modes=("paper",), rig_track_ids=None,
                       progress=progress)
    for k in ("registration", "similarity.paper"):
        for s in seq.timings.get(k, []):
            timings.add(f"frame.{k.split('.')[0] if k == 'registration' else 'similarity'}", s)
    out = []
    for p, lk in zip(seq.poses, seq.likelihoods["paper"], strict=True):
        ok = bool(lk.informative) and np.isfinite(lk.offset)
        out.append(
            FrameEstimate(
                p.frame,
                p.stamp,
                float(lk.offset) if ok else float("nan"),
                FRAME_PERIOD / np.sqrt(12) if ok else float("nan"),
                p.T_map_sensor,
                None,
                FrameStatus.OK if ok else FrameStatus.UNVERIFIABLE,
                reason="" if ok else (p.problem or "no informative reference frame (flat G-ICP RMSE curve)"),
            )
        )
    return out, {"similarity": [lk.contrast for lk in seq.likelihoods["paper"]]}


def matches_by_reference(estimates: list[FrameEstimate], time_reference: list[str]) -> dict[str, int]:
    """Accepted time matches per reference that gave them (``SyncRun.time_reference``)."""
    counts: dict[str, int] = {}
    for e, r in zip(estimates, time_reference, strict=True):
        if r and e.used.get("time_match"):
            counts[r] = counts.get(r, 0) + 1
    return counts


# ------------------------------------------------------------------------------------------------ driver
def synchronise(
    ds: Dataset, mode: str = "offline", method: str = "fg", cfg: SyncConfig | None = None, progress: bool = False,
    target: str | None = None, reference_model: ReferenceModel | None = None, inputs_checked: bool = False,
) -> SyncRun:
    """Synchronise one target (``target``: its name; default the dataset's first) against the dataset's
    references (several: in the first one's map frame, ``docs/scale.md``); one row per target frame.
    ``reference_model``: stages a-c on them, built before (by
    :func:`~lidar_fg.pipeline.run.build_reference_models` with ``cfg.pipeline``) and shared by several targets
    (:mod:`lidar_fg.fleet` runs every target of a dataset; ``inputs_checked``: its :func:`check_inputs` warnings
    were given before the run, and are not repeated)."""
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    if method == "paper" and mode == "online":
        raise InputError("the paper's method is a batch assignment; use --mode offline with --method paper")
    if method == "paper" and len(ds.references) > 1:
        log.warning("the paper's method uses the first reference only ('%s'); the others are ignored",
                    ds.references[0].name)
    cfg = cfg or SyncConfig()
    timings = Timings()
    if target is None and len(ds.targets) > 1:
        log.warning("%d target scanners in %s: only the first, '%s', is synchronised here (every target: "
                    "lidar_fg.fleet.synchronise_targets, or `lidar-fg sync`)", len(ds.targets), ds.root,
                    ds.target.name)
    if len(ds.targets) > 1 or target is not None:
        ds = ds.select(target)
    tgt = ds.target
    inputs = check_inputs(ds, warn=not inputs_checked)
    if reference_model is None:
        with timings.timer("stages_a_c.reference"):
            ref = build_reference_models(ds.references, cfg.pipeline, progress=progress)
    else:
        ref = reference_model
    with timings.timer("stages_a_c.target"):
        init = initialise_target(ref, tgt, cfg.pipeline)
    nav = navigation(ds, ref.T_map_world)
    runner = {"fg": {"offline": _offline_fg, "online": _online_fg}, "paper": {"offline": _paper}}[method][mode]
    estimates, extra = runner(ds, ref, init, nav, cfg, timings, progress)
    if mode != "online":  # (online: OnlineStream.push checked each estimate as it came)
        estimates = [checked_pose(e, init, ref, cfg) for e in estimates]
    origin_world = invert(ref.T_map_world)[:3, 3]
    sim = extra.pop("similarity", [float("nan")] * len(estimates))
    seq = extra.pop("sequence", None)
    liks = seq.likelihoods.get(cfg.variant if method == "fg" else "paper", []) if seq is not None else []
    time_ref = [(lk.reference or ref.name) if lk.informative else "" for lk in liks] or [""] * len(estimates)
    extra["matches_by_reference"] = matches_by_reference(estimates, time_ref)
    rows = [
        e.to_sync_row(origin_world, ref.times, s)
        for e, s in zip(estimates, sim, strict=True)
    ]
    if len(rows) != len(tgt):
        raise RuntimeError(f"internal error: {len(rows)} rows for {len(tgt)} target frames")
    cov = np.stack([e.pose_covariance if e.pose_covariance is not None else np.full((6, 6), np.nan) for e in estimates])
    info = {
        "initial_pose_method": init.method,
        "initial_pose_verified": not init.pose_problem,
        "rig_sightings": len(init.rig_sightings),
        "basemap": repr(ref.basemap),
        "inputs": inputs,
        **extra,
    }
    status = [r.status for r in rows]
    used = [e.used for e in estimates if e.used]
    log.info("sync (%s, %s): %d frames %s; accepted time matches %d, rig sightings %d, clock steps %s, match scale %s",
             mode, method, len(rows), {s: status.count(s) for s in dict.fromkeys(status)},
             sum(bool(u.get("time_match")) for u in used), sum(int(u.get("rig", 0)) for u in used),
             extra.get("ntp_steps_detected", "-"), f"{extra['match_scale']:.2f}" if "match_scale" in extra else "-")
    return SyncRun(ds, mode, method, cfg, rows, origin_world, timings, cov, info, estimates, ref, seq, init, time_ref)


def write_outputs(out: str | Path, run: SyncRun, command: str | None = "sync") -> dict[str, Path]:
    """``sync.csv``, ``trajectory.tum``, ``summary.json``, ``config.json`` and ``estimates.npz`` (per-frame
    6x6 pose covariances in the map frame, [rot, trans], for NEES, and the reference that timed each frame). The
    folder's marker lists them as this run's outputs (``command`` None: the caller writes more and marks the
    folder itself)."""
    out = check_output(out, "sync", sources=(run.dataset.root,), must_be_empty=False)
    out.mkdir(parents=True, exist_ok=True)
    run_id = mark_output(out, command, files=(), complete=False) if command else None
    paths = {
        "sync": write_sync_csv(out / "sync.csv", run.rows, n_frames=len(run.dataset.target)),
        "trajectory": write_trajectory_tum(out / "trajectory.tum", run.rows),
        "config": run.cfg.save(out / "config.json"),
    }
    save_npz(out / "estimates.npz", pose_covariance=run.pose_covariance,
             time_reference=np.array(run.time_reference or [""] * len(run.rows), dtype=str))
    paths["estimates"] = out / "estimates.npz"
    paths["summary"] = write_summary(out / "summary.json", run.summary())
    if command:
        mark_output(out, command, files=paths.values(), run_id=run_id)
    return paths
