"""End-to-end synchronisation on simulated scenarios: fg offline, fg online and the paper's method in the
same process on the same data, evaluated against truth (targets: ``docs/design.md`` section 8)."""

from __future__ import annotations

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.evaluate import evaluate_run
from lidar_fg.sync import SyncConfig, synchronise, write_outputs

TARGETS = {
    "offset_rmse_ms": {"same_pattern": 5.0, "cross_pattern": 10.0},
    "frame_assignment": {"same_pattern": 0.98, "cross_pattern": 0.90},
    "position_rmse_m": 0.05,
    "rotation_rmse_deg": 0.3,
    "online_p95_ms_per_frame": 100.0,
}


def run_scenario(ctx: BenchContext, scenario: str, frames: int, seed: int) -> dict:
    from lidar_fg.sim import simulate

    ds = load_dataset(simulate(scenario, out=ctx.tmp / scenario, frames=frames, seed=seed, progress=False))
    out: dict = {"scenario": scenario, "seed": seed, "targets": TARGETS}
    for mode, method in (("offline", "fg"), ("online", "fg"), ("offline", "paper")):
        name = f"{method}_{mode}"
        with ctx.timer(f"{name}.total"):
            run = synchronise(ds, mode=mode, method=method, cfg=SyncConfig())
        write_outputs(ctx.tmp / name, run)
        ev = evaluate_run(ds.root, ctx.tmp / name)
        for k, v in run.timings.samples.items():
            if k.startswith("frame."):
                for x in v:
                    ctx.add(f"{name}.{k}", x)
        out[name] = {
            "offset_rmse_ms": ev["offset_ms_after_convergence"]["rmse"],
            "offset_p95_ms": ev["offset_ms_after_convergence"]["p95_abs"],
            "offset_rmse_ms_all_frames": ev["offset_ms_all_frames"]["rmse"],
            "frames_to_converge": ev["frames_to_converge"],
            "frame_assignment": ev["frame_assignment_rate"],
            "position_rmse_m": ev["translation_m"]["rmse"],
            "rotation_rmse_deg": ev["rotation_deg"]["rmse"],
            "nees_offset": ev["nees_offset_mean"],
            "nees_pose_per_dof": ev["nees_pose_per_dof_mean"],
            "status": run.summary()["status_counts"],
        }
    p, f = out["paper_offline"], out["fg_offline"]
    out["ratio_paper_over_fg"] = {
        "offset_rmse_all_frames": p["offset_rmse_ms_all_frames"] / max(f["offset_rmse_ms_all_frames"], 1e-9),
        "frame_assignment_fg_over_paper": f["frame_assignment"] / max(p["frame_assignment"], 1e-9),
    }
    return out


@benchmark("sync.rooftop", "end-to-end sync, rooftop (Horizon vs walking Avia, same pattern)")
def _rooftop(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "rooftop", 40 if ctx.quick else 300, seed=1)


@benchmark("sync.playground", "end-to-end sync, playground (VLP-32C vs fixed Avia, cross pattern)")
def _playground(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "playground", 40 if ctx.quick else 300, seed=1)


@benchmark("sync.street", "end-to-end sync, street (roadside VLP-32C vs vehicle Avia)")
def _street(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "street", 40 if ctx.quick else 300, seed=1)
