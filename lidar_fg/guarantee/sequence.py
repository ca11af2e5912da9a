"""Stage d over a whole target recording: register every frame, relative poses, the persistence filter,
then each mode's offset likelihood (``frame``, ``continuous``, ``paper``); see ``docs/similarity.md``."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lidar_fg.guarantee.config import SimilarityConfig
from lidar_fg.guarantee.deskew import twists_from_poses
from lidar_fg.guarantee.likelihood import OffsetLikelihood
from lidar_fg.guarantee.paper import PaperConfig, PaperTimeGuarantee
from lidar_fg.guarantee.position import Placement, TargetPose, prepare_map, register_relative, register_target_frame
from lidar_fg.guarantee.references import time_similarity
from lidar_fg.pipeline.run import ReferenceModel
from lidar_fg.progress import progress as progress_bar
from lidar_fg.registration import RegistrationResult

log = logging.getLogger(__name__)


@dataclass
class SequenceResult:
    """Per target frame: the registered pose, the relative pose to the previous frame, and the offset
    likelihoods of each mode (``frame``, ``continuous``, ``paper``)."""

    frames: np.ndarray  # target frame indices processed
    poses: list[TargetPose]
    relative: list[RegistrationResult | None]
    likelihoods: dict[str, list[OffsetLikelihood]]
    timings: dict[str, list[float]] = field(default_factory=dict)

    def offsets(self, mode: str) -> np.ndarray:
        return np.array([lk.offset for lk in self.likelihoods[mode]])

    def __repr__(self) -> str:
        ms = {k: f"{1e3 * np.median(v):.1f} ms" for k, v in self.timings.items() if v}
        return f"SequenceResult({len(self.frames)} frames, modes={list(self.likelihoods)}, median {ms})"


def run_sequence(
    ref: ReferenceModel,
    target,
    T_map_sensor_init: np.ndarray,
    cfg: SimilarityConfig | None = None,
    frames: np.ndarray | None = None,
    modes: tuple[str, ...] = ("frame", "continuous", "paper"),
    rig_track_ids: list[int] | None = None,
    paper_cfg: PaperConfig | None = None,
    placement: Callable[[TargetPose], Placement] | None = None,
    probes: list[np.ndarray | None] | None = None,
    progress: bool = False,
    neighbour_rig_ids: list[list[int] | None] | None = None,
) -> SequenceResult:
    """Stage d over a target recording: register every frame against the base map (deskewed with the
    twist of the initial poses), relative poses, the persistence filter, then each mode's likelihood
    (``placement(pose)``: where a frame lies for each candidate offset, see ``TimeSimilarity.curve``;
    ``probes``: per frame, map-frame basin probes or None, see :func:`register_target_frame`; ``progress``: a bar per
    loop). With ``ref.neighbours`` (several references) the map is all their static maps and each frame's time
    match the best of theirs (:mod:`lidar_fg.guarantee.references`; ``neighbour_rig_ids``: the rig's tracks in each)."""
    cfg = cfg or SimilarityConfig()
    frames = np.arange(len(target)) if frames is None else np.asarray(frames)
    map_cloud = prepare_map(ref, cfg.pose)
    twists = twists_from_poses(T_map_sensor_init, target.stamps)
    timings: dict[str, list[float]] = {"registration": [], "relative": []}
    poses, rel = [], []
    for k in progress_bar(frames, len(frames), "stage d: registration", progress, leave=False):
        p = register_target_frame(map_cloud, target[int(k)], T_map_sensor_init[int(k)], cfg.pose, twists[int(k)],
                                  None if probes is None else probes[int(k)])
        timings["registration"].append(p.seconds)
        r = None
        if cfg.relative and poses and poses[-1].frame == p.frame - 1:
            t0 = time.perf_counter()
            r = register_relative(poses[-1], p, cfg.pose)
            timings["relative"].append(time.perf_counter() - t0)
        if poses:
            poses[-1].prepared = None  # its next frame has used it: keep one prepared cloud, not one per frame
        poses.append(p)
        rel.append(r)
    if poses:
        poses[-1].prepared = None  # nothing after stage d's registrations needs it (and it does not pickle)
    sim = time_similarity(ref, cfg.time, rig_track_ids, neighbour_rig_ids)
    for p in poses:
        sim.observe(p)
    paper = PaperTimeGuarantee(ref, paper_cfg) if "paper" in modes else None
    liks: dict[str, list[OffsetLikelihood]] = {m: [] for m in modes}
    for p in progress_bar(poses, len(poses), "stage d: time similarity", progress, leave=False):
        for m in modes:
            t0 = time.perf_counter()
            if m == "paper":
                lk = paper.assign(p, (-cfg.time.window_s, cfg.time.window_s))
            else:
                lk = sim.curve(p, m, placement=None if placement is None else placement(p))
            timings.setdefault(f"similarity.{m}", []).append(time.perf_counter() - t0)
            liks[m].append(lk)
    ok = [p.result.ok for p in poses]
    log.info("stage d: %d of %d frames registered against the base map (median fitness %.2f), %d relative poses; "
             "informative time matches: %s", sum(ok), len(poses),
             float(np.median([p.result.fitness for p in poses])) if poses else float("nan"),
             sum(r is not None and r.ok for r in rel),
             ", ".join(f"{m} {sum(bool(lk.informative) for lk in v)} of {len(v)}" for m, v in liks.items()))
    return SequenceResult(frames, poses, rel, liks, timings)


def nearest_frame(ref_times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the reference frame whose stamp is nearest to each time (-1 for NaN)."""
    t = np.asarray(t, float)
    i = np.clip(np.searchsorted(ref_times, t), 1, len(ref_times) - 1)
    left = np.abs(t - ref_times[i - 1]) <= np.abs(ref_times[i] - t)
    out = np.where(left, i - 1, i)
    return np.where(np.isfinite(t), out, -1)
