"""Online cost per target frame against one bare small_gicp registration of the same frame, in one run.

Machines of this kind differ 4-5x in speed, so the figure that travels is a ratio (issue: online at sensor rate): the
online loop's cost per frame (``frame.total``: coarse offset when needed, map registration and its probes,
frame-to-frame registration, time similarity, iSAM2 update with marginals) over one bare small_gicp G-ICP of the same
frame against the same prebuilt map from the online estimate of its pose (small_gicp's own preprocessing of the frame,
nothing else). Goal: at most 1.5x, median and p95. Each stage's median and p95 come with it, and the run's accuracy
against truth (a speed-up that costs accuracy is not one).
"""

from __future__ import annotations

import resource
import time

import numpy as np

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.evaluate import evaluate_run

GOAL_RATIO = 1.5
STAGES = ("frame.coarse_offset", "frame.registration", "frame.relative", "frame.similarity", "frame.update",
          "frame.total")


def bare_registration_seconds(run, cfg) -> np.ndarray:
    """Per target frame of an online ``run``: seconds of one small_gicp G-ICP of the raw frame (downsampled and its
    covariances estimated by small_gicp) against the run's prebuilt map, from the run's estimate of its pose."""
    import small_gicp

    from lidar_fg.guarantee.position import prepare_map

    rc = cfg.similarity.pose.registration
    map_cloud = prepare_map(run.reference, cfg.similarity.pose)
    out = np.full(len(run.rows), np.nan)
    for k, (frame, est) in enumerate(zip(run.dataset.target, run.estimates, strict=True)):
        pts = np.asarray(frame.points, np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        T = est.T_map_sensor
        if len(pts) < rc.num_neighbors or T is None or not np.all(np.isfinite(T)):
            continue
        t0 = time.perf_counter()
        src, _ = small_gicp.preprocess_points(pts, downsampling_resolution=rc.voxel_size,
                                              num_neighbors=rc.num_neighbors, num_threads=rc.num_threads)
        small_gicp.align(map_cloud.backend_cloud, src, map_cloud.backend_tree, T, registration_type="GICP",
                         max_correspondence_distance=rc.max_correspondence_distance, num_threads=rc.num_threads,
                         max_iterations=rc.max_iterations)
        out[k] = time.perf_counter() - t0
    return out


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"n": 0, "median": None, "p95": None}
    return {"n": int(len(x)), "median": float(np.median(x)), "p95": float(np.percentile(x, 95))}


def profile_online(ctx: BenchContext, scenario: str, frames: int, seed: int = 1) -> dict:
    from lidar_fg.sim import simulate
    from lidar_fg.sync import SyncConfig, synchronise, write_outputs

    ds = load_dataset(simulate(scenario, out=ctx.tmp / scenario, frames=frames, seed=seed, progress=False))
    cfg = SyncConfig()
    run = synchronise(ds, mode="online", method="fg", cfg=cfg, progress=False)
    write_outputs(ctx.tmp / f"{scenario}_online", run)
    ev = evaluate_run(ds.root, ctx.tmp / f"{scenario}_online")
    bare = bare_registration_seconds(run, cfg)
    per_frame = {k: np.asarray(run.timings.samples.get(k, []), float) for k in STAGES}
    for k in STAGES:
        for s in per_frame[k]:
            ctx.add(f"{scenario}.{k}", s)
    for s in bare[np.isfinite(bare)]:
        ctx.add(f"{scenario}.bare_small_gicp", s)
    total = per_frame["frame.total"]
    ratio = total / bare if len(total) == len(bare) else np.full(len(bare), np.nan)
    # flat over the run? the median per tenth of the frames, and the process's peak resident memory
    tenths = [float(1e3 * np.median(c)) for c in np.array_split(total, 10) if len(c)]
    t, b = _stats(total), _stats(bare)
    stage = run.timings.summary()
    return {
        "scenario": scenario,
        "seed": seed,
        "frames": len(ds.target),
        "ms": {k.removeprefix("frame."): {"median": stage[k]["median_ms"], "p95": stage[k]["p95_ms"]} if k in stage
               else {"median": None, "p95": None} for k in STAGES},
        "bare_small_gicp_ms": {"median": None if b["median"] is None else 1e3 * b["median"],
                               "p95": None if b["p95"] is None else 1e3 * b["p95"]},
        # the goal: the online loop's median and p95 over the bare registration's median and p95
        "ratio_median": None if b["median"] is None else t["median"] / b["median"],
        "ratio_p95": None if b["p95"] is None else t["p95"] / b["p95"],
        "per_frame_ratio": {q: v for q, v in _stats(ratio).items() if q != "n"},
        "goal_ratio": GOAL_RATIO,
        "total_ms_median_per_tenth": tenths,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # Linux: KiB
        "accuracy": {
            # after convergence = from the last frame off by 10 ms or more: one late outlier leaves nothing (None)
            "offset_rmse_ms": ev["offset_ms_after_convergence"]["rmse"],
            "offset_rmse_ms_all_frames": ev["offset_ms_all_frames"]["rmse"],
            "frames_to_converge": ev["frames_to_converge"],
            "frame_assignment": ev["frame_assignment_rate"],
            "position_rmse_m": ev["translation_m"]["rmse"],
        },
    }


def profile_markdown(results: dict) -> str:
    rows = [(name, e["metrics"]) for name, e in results.get("benchmarks", {}).items()
            if name.startswith("profile.") and e.get("metrics", {}).get("ratio_median") is not None]
    if not rows:
        return ""
    stages = [k.removeprefix("frame.") for k in STAGES]
    lines = ["| scenario | frames | " + " | ".join(f"{s} ms (median / p95)" for s in stages)
             + " | bare small_gicp ms | ratio median | ratio p95 | goal |",
             "|---" * (len(stages) + 6) + "|"]
    for _, r in rows:
        def cell(d: dict) -> str:
            return "-" if d["median"] is None else f"{d['median']:.1f} / {d['p95']:.1f}"
        ok = r["ratio_median"] is not None and max(r["ratio_median"], r["ratio_p95"]) <= GOAL_RATIO
        lines.append(f"| {r['scenario']} | {r['frames']} | " + " | ".join(cell(r["ms"][s]) for s in stages)
                     + f" | {cell(r['bare_small_gicp_ms'])} | {r['ratio_median']:.2f} | {r['ratio_p95']:.2f} | "
                     + ("reached" if ok else f"missed (<= {GOAL_RATIO})") + " |")
    return "\n".join(lines) + "\n"


def _make(scenario: str, description: str):
    @benchmark(f"profile.{scenario}", description, report=profile_markdown)
    def body(ctx: BenchContext) -> dict:
        return profile_online(ctx, scenario, ctx.frames or (20 if ctx.quick else 150))

    return body


for _scenario, _what in (("rooftop", "walking Avia with GNSS"), ("playground", "fixed Avia, no pose"),
                         ("street", "Avia on a car")):
    _make(_scenario, f"online cost per frame vs one bare small_gicp registration of the same frame, {_scenario} "
                     f"({_what}); goal <= {GOAL_RATIO}x")
