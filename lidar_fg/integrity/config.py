"""Configuration of the integrity tests (saved with every ``detect`` run)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lidar_fg.config import Config
from lidar_fg.sync import MODES, SyncConfig

TESTS = ("global_chi2", "free_space", "missing_return", "time_nis", "time_cusum", "duplicate")


@dataclass
class IntegrityConfig(Config):
    """Parameters of the tests (metres, seconds). Nulls are fitted on the data; these only shape evidence."""

    alpha: float = 0.01  # family-wise level of each frame's verdict (Bonferroni over the tests that ran)
    tests: tuple[str, ...] = TESTS
    max_range_m: float = 40.0  # reference objects this far from the target at most are tested
    window_frames: int = 2  # reference frames either side of the frame's time: their union is "now"
    # a frame farther than this many reference periods from the nearest reference sweep has nothing to be checked
    # against (a reference outage): no spatial evidence, so no verdict (the time similarity's reach, 1.5 periods).
    # Before this rule a 5 s outage on street seed 1001 gave 6 spoofed verdicts in the gap (faults.reference_outage)
    max_reference_gap_periods: float = 1.5
    support_m: float = 0.35  # a target point within this of a reference point "now" is explained
    cluster_eps_m: float = 0.3  # unexplained target points are clustered with this link distance ...
    cluster_eps_per_m: float = 0.02  # ... plus this per metre of range (PJLab: 0.3-0.5 m ray spacing at 12 m)
    cluster_min_points: int = 3
    min_height_m: float = 0.3  # points lower than this above the ground are ground (explained)
    core_m: float = 0.05  # a ray passing this close to a point (of the other scanner) ...
    object_hit_m: float = 0.35  # missing return: a target return this close to an object's point is on it
    object_core_m: float = 0.05  # ... and a target ray passing this close to one of its points crosses it
    through_margin_m: float = 0.5  # ... and returning at least this far beyond it passes through it
    min_through: int = 2  # a point is contradicted by at least this many reference rays passing through it
    min_verifiable: int = 3  # a cluster is tested when at least this many of its points are verifiable
    residual_cap: float = 25.0  # per-point whitened residual cap (chi2(3) units); unmatched points get it
    rig_clearance_m: float = 2.0  # reference clusters this close to the target sensor are its own rig
    min_object_points: int = 5  # reference clusters smaller than this are not tested for missing returns
    duplicate_min_points: int = 100  # frames with fewer points are not tested for replay (nothing to repeat)
    max_clock_step_s: float = 0.05  # a consistent offset change up to this is a clock step, beyond: tampering
    max_innovation_s: float = 0.03  # the clock track never takes a match further than this from its prediction
    # the pose-time residual (GNSS vs the content's pose) in the time tests: off, its clean tail is heavy (fitted,
    # seeds in bench/seeds.py FITTED)
    # (rooftop seed 1, 150 frames: 9 of 63 clean frames flagged with it, 0 without; a 100 ms delay still missed)
    pose_time: bool = False
    cusum_k: float = 2.0  # CUSUM allowance (chi2(1) units per frame)
    cusum_sim_frames: int = 200_000  # bootstrap frames with time evidence for the CUSUM threshold
    trim_p: float = 1e-3  # calibration: frames/clusters below this p under the current fit are left out
    seed: int = 0

    choices = {"tests": TESTS}


@dataclass
class DetectConfig(Config):
    """``lidar-fg detect``: the synchronisation it runs first, then the integrity tests."""

    sync: SyncConfig = field(default_factory=SyncConfig)
    integrity: IntegrityConfig = field(default_factory=IntegrityConfig)
    mode: str = "offline"  # sync mode: "offline" | "online"

    choices = {"mode": MODES}
