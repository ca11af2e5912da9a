"""Paper stages a-c on simulated scenarios: accuracy against truth and per-stage time per frame, next to
the paper's Table 2 (ms per frame: preprocessing 12.4 reference / 1.1 target, observation position
identification 95.8, data cleaning 415.7)."""

from __future__ import annotations

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.pipeline import evaluate_initial_pose, evaluate_motion, evaluate_rig
from lidar_fg.pipeline.preprocess import preprocess_target
from lidar_fg.pipeline.run import PipelineConfig, build_reference_model, initialise_target

PAPER_TABLE2_MS = {
    "preprocess.reference": 12.4,
    "preprocess.target": 1.1,
    "observation_position_identification": 95.8,
    "data_cleaning": 415.7,
}


def run_stages(ctx: BenchContext, scenario: str, frames: int, seed: int = 0, cfg: PipelineConfig | None = None) -> dict:
    from lidar_fg.sim import simulate

    cfg = cfg or PipelineConfig()
    path = simulate(scenario, out=ctx.tmp / scenario, frames=frames, seed=seed, progress=False)
    ds = load_dataset(path)
    ref = build_reference_model(ds.reference, cfg)
    init = initialise_target(ref, ds.target, cfg)
    for f in ds.target:
        with ctx.timer("preprocess.target"):
            preprocess_target(f, cfg.preprocess)
    ctx.merge(ref.timings)
    ctx.merge(init.timings)
    n_ref = len(ref.frames)
    s = ctx.summary()
    per_frame = {
        "preprocess.reference": s["preprocess.reference"]["median_ms"],
        "preprocess.target": s["preprocess.target"]["median_ms"],
        # per reference frame: motion detection + clustering + tracking, plus the base map amortised
        "observation_position_identification": s["locate.motion"]["median_ms"]
        + s["basemap.build"]["total_ms"] / n_ref
        + sum(v["total_ms"] for k, v in s.items() if k.startswith("locate.") and k != "locate.motion") / len(ds.target),
        # planes + ground filling once per map, the common region once per target
        "data_cleaning": (s["clean.planes_and_fill"]["total_ms"] + s["clean.region"]["total_ms"]) / n_ref,
    }
    return {
        "scenario": scenario,
        "target_frames": len(ds.target),
        "reference_frames": n_ref,
        "motion": evaluate_motion(ds, ref),
        "rig_and_initial_pose": evaluate_rig(ds, ref, init) | evaluate_initial_pose(ds, ref, init),
        "ms_per_frame": per_frame,
        "paper_ms_per_frame": PAPER_TABLE2_MS,
        "config": cfg.to_dict(),
    }


@benchmark("pipeline.rooftop", "stages a-c on rooftop (Horizon reference, walking Avia target with GNSS/AHRS)")
def _rooftop(ctx: BenchContext) -> dict:
    return run_stages(ctx, "rooftop", 40 if ctx.quick else 300)


@benchmark("pipeline.playground", "stages a-c on playground (VLP-32C reference, fixed Avia target, no pose)")
def _playground(ctx: BenchContext) -> dict:
    return run_stages(ctx, "playground", 40 if ctx.quick else 300)


@benchmark("pipeline.street", "stages a-c on street (roadside reference, vehicle-mounted target)")
def _street(ctx: BenchContext) -> dict:
    return run_stages(ctx, "street", 40 if ctx.quick else 300)


@benchmark("pipeline.basemap_methods", "base map: per-voxel temporal statistics vs the paper's elevation grid")
def _basemap_methods(ctx: BenchContext) -> dict:
    """Moving-point precision/recall of both base-map models on all three scenarios (100 frames, seed 1)."""
    from lidar_fg.pipeline.basemap import BaseMapConfig
    from lidar_fg.sim import simulate

    out = {}
    for scenario in ("rooftop", "playground", "street"):
        ds = load_dataset(
            simulate(scenario, out=ctx.tmp / scenario, frames=30 if ctx.quick else 100, seed=1, progress=False)
        )
        for method in ("voxel_temporal", "elevation_grid"):
            cfg = PipelineConfig(basemap=BaseMapConfig(method=method))
            with ctx.timer(f"{scenario}.{method}.reference_model"):
                ref = build_reference_model(ds.reference, cfg)
            m = evaluate_motion(ds, ref)
            out[f"{scenario}.{method}"] = {
                k: m[k]
                for k in (
                    "precision",
                    "recall",
                    "recall_by_kind",
                    "false_moving_points_per_frame",
                    "false_clusters_per_frame",
                )
            }
    return out
