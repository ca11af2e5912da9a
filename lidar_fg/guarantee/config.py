"""Configuration of stage d (position and time guarantee); see ``docs/similarity.md``.

:class:`SimilarityConfig` is the ``similarity`` section of ``SyncConfig`` (saved in every run's config.json).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lidar_fg.config import Config
from lidar_fg.guarantee.time_refine import TimeRefineConfig
from lidar_fg.pipeline.preprocess import PreprocessConfig
from lidar_fg.registration import RegistrationConfig


@dataclass
class PoseConfig(Config):
    """Position guarantee: target preprocessing, deskewing and G-ICP against the base map."""

    registration: RegistrationConfig = field(
        default_factory=lambda: RegistrationConfig(max_correspondence_distance=0.5)
    )
    preprocess: PreprocessConfig = field(default_factory=lambda: PreprocessConfig(voxel_size=0.1, max_range=80.0))
    deskew: bool = True  # move every point to the sweep start with a constant-velocity twist
    second_pass: bool = True  # re-register once when the first pass moved the pose by more than half a voxel.
    # Off was tried (issue 16, d385b44 .. 9159f3c): online map registration p95 rooftop 142 -> 72 ms, street 439 ->
    # 231 ms; the evaluation seeds 1001-1004 x 40 (rooftop, street, offline and online) the same within 0-4 ms per
    # seed with the deterministic plane fit (generality_9159f3c, off, against a run with it on), rooftop FAR at 0.01
    # 9.4 -> 5.7 %; but on rooftop seed 1 at 30 frames (the notebook) a spurious 47 ms clock step from frame 14 on.
    # Back on until the step detector is sound (issue 13); `similarity.pose.second_pass=false` for the speed
    degenerate_ratio: float = 1e-3  # > 0: keep the initial pose along information directions weaker than
    # this fraction of the strongest (solution remapping; flat decks leave x, y, yaw unobservable)
    lever_m: float = 10.0  # rotation -> displacement scale used to compare rotation and translation information
    probe_m: float = 0.0  # > 0: a navigated target's frames are registered again from the initial pose moved this far
    # along (and across) the velocity, to measure how much of its start the registration keeps (position.probe_basin),
    # and the time match places them by it (estimation.coupling.placement). Off by default: 0.3 m helped on rooftop
    # development seed 202 (14.6 -> 3.0 ms), street 201 (5.3 -> 2.5 ms) and rooftop evaluation seed 1004 (188 -> 60 ms)
    # but hurt rooftop seed 201 (5.8 -> 10.0 ms) and seed 1 (45 frames: 4.1 -> 28.3 ms, which made clean frames fail the
    # integrity tests); docs/similarity.md. With the map factor corrected for the kept start
    # (SyncConfig.basin_correction, on) at 0.3 m, rooftop development seeds 11, 13, 18, 21-25 (40 frames, offline): 21
    # 595 -> 474 ms (offset NEES 54 -> 21), 23 141 -> 40 ms, 22 28 -> 71 ms (NEES 1.0 -> 26: the time matches'
    # placement); with the placement off 22 32 ms, 23 99 ms: not a fix of seed 21 (its registrations err by ~1 m
    # across the track, not by their start)
    probe_across: bool = True  # probe across the velocity too
    probe_scales_information: bool = False  # also scale the map factor's information along a probe by (1 - r)^2
    # (off: measured worse on every development seed it changed, e.g. rooftop seed 1, 22 frames: 24.6 vs 7.8 ms; the
    # probe then only places the frame for the time match, see estimation.coupling.placement)
    max_retained: float = 0.5  # keeping more than this fraction of the start: no information along the velocity


@dataclass
class TimeConfig(Config):
    """Time similarity on the dynamic part of the scene."""

    window_s: float = 0.6  # search window: stamp +- window_s (unless a predicted window is given)
    fine_step_s: float = 0.005  # continuous-time grid step (around the best minima of the coarse grid)
    coarse_step_s: float = 0.02  # continuous-time coarse grid over the whole window
    refine_minima: int = 2  # local minima of the coarse grid refined on the fine grid
    refine_halfwidth_s: float = 0.04
    truncation_m: float = 0.5  # c of rho(r) = min(r, c)^2 / c^2
    region_cell_m: float = 1.0  # common-region grid
    min_clearance_m: float = 0.15  # target dynamic points must stand this high above the reference ground
    min_cluster_points: int = 5  # target dynamic points in smaller clusters are noise
    max_range_m: float = 30.0  # target dynamic points farther from the target are too sparse to trust
    persistence_voxel_m: float = 0.4  # target "dynamic" voxels flagged in most nearby frames are unmapped
    persistence_frames: int = 10  # structure, not movers (a still object carries no time information):
    persistence_fraction: float = 0.6  # flagged in >= this fraction of the +-persistence_frames frames
    cluster_eps_m: float = 0.5
    rig_radius_m: float = 1.2  # reference moving points this close (2D) to the target sensor are its own rig
    min_dynamic_points: int = 15  # fewer target or reference dynamic points -> not informative
    velocity_window_s: float = 0.3  # track velocity: linear fit over clusters within this half-window
    time_slices: int = 5  # target sweep split into this many slices of per-point time (continuous variant)
    reference_frames_per_candidate: int = 2  # continuous: nearest reference frames merged per instant
    flat_contrast: float = 0.05  # (median - min) cost below this -> flat -> not informative
    multimodal_ratio: float = 0.5  # a second minimum within this fraction of the main dip -> multimodal
    multimodal_separation_s: float = 0.05
    surface_offset_m: float = 0.10  # push every dynamic point this far away from its scanner (horizontal):
    # a scanner sees the near side of an object; two scanners on opposite sides see surfaces ~0.3 m apart,
    # which at walking speed is a 0.25 s bias. Pushed back, both approximate the object's middle.
    sigma_scale: float = 2.6  # multiplies the curvature sigma. Fitted (seeds: bench/seeds.py FITTED): robust (MAD) std
    # of z = error / sigma of the informative continuous matches, rooftop seed 1, 40 frames: 2.63 at scale 1 (plain std
    # 9.0: 30 % of |z| > 3 are outliers, which the graph's Huber kernel takes). `python scripts/calibrate_sync.py
    # DATASET`; see docs/sync.md for the end-to-end offset NEES before/after.
    sigma_floor_s: float = 0.002
    refine: TimeRefineConfig = field(default_factory=TimeRefineConfig)  # Gauss-Newton on co-visible surfaces


@dataclass
class SimilarityConfig(Config):
    """Stage d: position guarantee, time similarity and the frame-to-frame relative poses."""

    pose: PoseConfig = field(default_factory=PoseConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    relative: bool = True  # frame-to-frame G-ICP between consecutive frames
