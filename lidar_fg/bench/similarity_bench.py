"""Stage d (position + time guarantee) on simulated scenarios, ours next to the paper's method in the same
run: frame assignment rate, offset error, z-score spread of sigma, registration error, ms per frame; the
paper's Figure 15; and G-ICP on the real small_gicp pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.geometry import T_from_columns, invert, make_T, rotation_angle_deg
from lidar_fg.guarantee import SimilarityConfig, run_sequence
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.guarantee import evaluate_offsets, evaluate_poses, figure15
from lidar_fg.metrics.pipeline import evaluate_initial_pose
from lidar_fg.pipeline.run import PipelineConfig, build_reference_model, initialise_target

REAL_PAIR = Path("/work/shared/data/real/small_gicp")


def truth_poses_map(truth_frames: dict, T_map_world: np.ndarray) -> np.ndarray:
    return T_map_world @ T_from_columns(truth_frames)


def perturbed_truth_init(truth_frames: dict, T_map_world: np.ndarray) -> np.ndarray:
    """A fixed target's initial pose as a working stage b would give it: the truth of frame 0 moved by
    (0.15, -0.10, 0.05) m and 1 deg of yaw (used where global registration fails, see docs/similarity.md)."""
    from scipy.spatial.transform import Rotation

    T = truth_poses_map(truth_frames, T_map_world)
    P = make_T(Rotation.from_rotvec(np.radians([0.0, 0.0, 1.0])).as_matrix(), [0.15, -0.10, 0.05])
    return np.tile(T[0] @ P, (len(T), 1, 1))


def run_stage_d(
    ctx: BenchContext,
    scenario: str,
    frames: int,
    seed: int,
    init_mode: str = "pipeline",
    modes: tuple[str, ...] = ("frame", "continuous", "paper"),
    cfg: SimilarityConfig | None = None,
) -> dict:
    from lidar_fg.sim import simulate

    cfg = cfg or SimilarityConfig()
    with ctx.timer("simulate"):
        path = simulate(scenario, out=ctx.tmp / scenario, frames=frames, seed=seed, progress=False)
    ds = load_dataset(path)
    tf = ds.truth().frames
    with ctx.timer("stages_a_c"):
        ref = build_reference_model(ds.reference, PipelineConfig())
        init = initialise_target(ref, ds.target, PipelineConfig())
    pipeline_init = evaluate_initial_pose(ds, ref, init)
    T_init = init.T_map_sensor if init_mode == "pipeline" else perturbed_truth_init(tf, ref.T_map_world)
    rig = init.rig.track_ids if init.rig is not None else None
    res = run_sequence(ref, ds.target, T_init, cfg, modes=modes, rig_track_ids=rig)
    for name, v in res.timings.items():
        for s in v:
            ctx.add(name, s)
    offsets = {m: evaluate_offsets(res.likelihoods[m], tf, ref.times) for m in modes}
    out = {
        "scenario": scenario,
        "seed": seed,
        "target_frames": len(ds.target),
        "reference_frames": len(ref.frames),
        "init_mode": init_mode,
        "pipeline_initial_pose": {k: v for k, v in pipeline_init.items() if k != "method"},
        "registration": evaluate_poses(res, tf, ref.T_map_world),
        "offset": offsets,
        "ms_per_frame": {k: 1e3 * float(np.median(v)) for k, v in res.timings.items() if v},
        "config": cfg.to_dict(),
    }
    curves = {m: res.likelihoods[m] for m in modes if m in ("frame", "paper")}
    out["figure15"] = {m: figure15(v, tf, ref.times) for m, v in curves.items()}
    if "paper" in offsets:
        p = offsets["paper"]["assignment_rate_all"]
        out["assignment_ratio_ours_over_paper"] = {
            m: (offsets[m]["assignment_rate_all"] / p if p > 0 else float("nan")) for m in modes if m != "paper"
        }
    return out


@benchmark("similarity.rooftop", "stage d on rooftop (Horizon vs Avia, same pattern, walking target): ours vs paper")
def _rooftop(ctx: BenchContext) -> dict:
    return run_stage_d(ctx, "rooftop", 40 if ctx.quick else 300, seed=1)


@benchmark("similarity.playground", "stage d on playground (VLP-32C vs Avia, cross pattern): ours vs paper")
def _playground(ctx: BenchContext) -> dict:
    return run_stage_d(ctx, "playground", 40 if ctx.quick else 300, seed=1, init_mode="truth_perturbed")


@benchmark("similarity.fig15", "paper Figure 15: frame assignment vs skipped reference frames (playground)")
def _fig15(ctx: BenchContext) -> dict:
    out = run_stage_d(
        ctx, "playground", 40 if ctx.quick else 150, seed=2, init_mode="truth_perturbed", modes=("frame", "paper")
    )
    return {k: out[k] for k in ("scenario", "seed", "target_frames", "figure15", "offset")}


@benchmark("registration.real_small_gicp", "G-ICP on the real small_gicp pair vs its ground-truth transform")
def _real(ctx: BenchContext) -> dict:
    from lidar_fg.io.frames import read_frame
    from lidar_fg.registration import RegistrationConfig, register

    if not (REAL_PAIR / "source.ply").is_file():
        return {"skipped": f"missing {REAL_PAIR}"}
    tgt = read_frame(REAL_PAIR / "target.ply", 0).points
    src = read_frame(REAL_PAIR / "source.ply", 0).points
    T_gt = np.loadtxt(REAL_PAIR / "T_target_source.txt")
    out = {}
    for backend in ("small_gicp", "open3d"):
        cfg = RegistrationConfig(backend=backend, voxel_size=0.25)
        for _ in range(ctx.repeat(5)):
            with ctx.timer(f"register.{backend}"):
                res = register(tgt, src, np.eye(4), cfg)
        E = invert(T_gt) @ res.T_target_source
        out[backend] = {
            "t_err_m": float(np.linalg.norm(E[:3, 3])),
            "r_err_deg": float(rotation_angle_deg(E[:3, :3])),
            "fitness": res.fitness,
            "inlier_rmse_m": res.inlier_rmse,
            "sigma_t_m": res.sigmas[3:].tolist(),
        }
    return out
