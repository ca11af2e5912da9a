"""Simulator benchmark: a two-scanner rooftop run (frames/s, points per frame per model)."""

from __future__ import annotations

import json
import time

from lidar_fg.bench.registry import BenchContext, benchmark


@benchmark("sim.rooftop_300", "simulate 300 rooftop frames, Horizon reference + Avia target (frames/s)")
def rooftop_300(ctx: BenchContext) -> dict:
    from lidar_fg.sim import simulate

    frames = 30 if ctx.quick else 300
    t0 = time.perf_counter()
    with ctx.timer("simulate"):
        out = simulate("rooftop", ctx.tmp / "rooftop", frames=frames, seed=0, progress=False)
    wall = time.perf_counter() - t0
    scene = json.loads((out / "truth" / "scene.json").read_text())
    n_ref = len(list((out / "reference" / "frames").iterdir()))
    n_tgt = len(list((out / "target" / "frames").iterdir()))
    ctx.add("per_target_frame", wall / max(n_tgt, 1))
    ppf = {scene["models"][role]: v for role, v in scene["points_per_frame"].items()}
    return {
        "frames": frames,
        "target_frames_written": n_tgt,
        "reference_frames_written": n_ref,
        "wall_s": wall,
        "frames_per_s": n_tgt / wall,
        "sweeps_per_s": (n_ref + n_tgt) / wall,
        "points_per_frame": ppf,
        "static_triangles": scene["n_static_triangles"],
        "actors": scene["n_actors"],
    }
