"""City scale: many targets and several references, serially and on Dask (``lidar-fg bench fleet.city``).

One simulated ``city`` (several references, ten or more targets) on an evaluation seed: the reference models are
built once (time, pickled size: what a Dask scatter sends to each worker), then every target is synchronised
serially, on a LocalCluster of 1 and of 2 workers; the Dask results must equal the serial ones row for row. Per
target: offset RMSE after convergence against truth, which references timed its frames and whether its clock held
where the timing reference changed. The figures feed the capacity plan in bench.md (:func:`fleet_markdown`).
"""

from __future__ import annotations

import dataclasses
import pickle
import time

import numpy as np

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.evaluate import evaluate_run

EVAL_SEED = 1001


def _rows_equal(a, b) -> bool:
    """Two runs' sync rows identical (NaN equal to NaN)."""
    if len(a.rows) != len(b.rows):
        return False
    for ra, rb in zip(a.rows, b.rows, strict=True):
        for x, y in zip(dataclasses.astuple(ra), dataclasses.astuple(rb), strict=True):
            if isinstance(x, float) and isinstance(y, float):
                if not (x == y or (np.isnan(x) and np.isnan(y))):
                    return False
            elif x != y:
                return False
    return True


def _crossings(run, truth_offset: np.ndarray) -> dict:
    """Which references timed the target's frames (accepted matches), and the offset error on both sides of each
    change of timing reference (ms): a target that leaves one reference for another keeps its clock when these
    are alike."""
    err = (np.array([row.offset for row in run.rows]) - truth_offset) * 1e3
    changes, last = [], None
    for k, r in enumerate(run.time_reference):
        if not r:
            continue
        if last is not None and r != last[1]:
            changes.append({"frame": k, "from": last[1], "to": r, "error_before_ms": float(err[last[0]]),
                            "error_after_ms": float(err[k])})
        last = (k, r)
    return {"matches_by_reference": run.info.get("matches_by_reference", {}), "reference_changes": changes}


def _beyond_3_sigma(run, truth_offset: np.ndarray) -> int:
    """Frames reported ``ok`` whose offset error exceeds three of their sigmas (confidently wrong)."""
    err = np.array([r.offset for r in run.rows]) - truth_offset
    sig = np.array([r.offset_sigma for r in run.rows])
    ok = np.array([r.status == "ok" for r in run.rows])
    return int(np.sum(ok & (np.abs(err) > 3 * sig)))


def fleet_city(ctx: BenchContext, seed: int, frames: int) -> dict:
    from lidar_fg.fleet import detect_targets, synchronise_targets, write_fleet_outputs
    from lidar_fg.integrity import DetectConfig
    from lidar_fg.pipeline.run import build_reference_models
    from lidar_fg.sim import simulate
    from lidar_fg.sync import SyncConfig

    with ctx.timer("simulate"):
        root = simulate("city", out=ctx.tmp / "city", frames=frames, seed=seed, progress=False)
    ds = load_dataset(root)
    cfg = SyncConfig()
    with ctx.timer("reference_models"):
        ref = build_reference_models(ds.references, cfg.pipeline)
    model_bytes = len(pickle.dumps(ref, protocol=pickle.HIGHEST_PROTOCOL))
    frame_bytes = [p.stat().st_size for r in ds.targets for p in (r.where).iterdir()]
    t0 = time.perf_counter()
    serial = synchronise_targets(ds, cfg=cfg, keep_details=True)  # stage d kept for detect below (memory, not rows)
    wall = {"serial": time.perf_counter() - t0}
    identical = {}
    for n in ((1,) if ctx.quick else (1, 2)):
        t0 = time.perf_counter()
        runs = synchronise_targets(ds, cfg=cfg, workers=n)
        wall[f"dask_{n}"] = time.perf_counter() - t0
        identical[f"dask_{n}"] = all(_rows_equal(serial[k], runs[k]) for k in serial)
    out = ctx.tmp / "out"
    write_fleet_outputs(out, serial)
    ev = evaluate_run(root, out)
    online = None
    if "online" in (ctx.modes or ("offline", "online")):  # the online stream of every target, serially, on the model
        t0 = time.perf_counter()
        runs = synchronise_targets(ds, mode="online", cfg=cfg, reference_model=ref)
        wall["serial_online"] = time.perf_counter() - t0
        write_fleet_outputs(ctx.tmp / "out_online", runs)
        ev_on = evaluate_run(root, ctx.tmp / "out_online")
        online = {"offset_rmse_ms": ev_on["offset_rmse_ms"],
                  "offset_rmse_ms_all_frames": ev_on["offset_rmse_ms_all_frames"],
                  "ok_frames": sum(r.status == "ok" for run in runs.values() for r in run.rows),
                  "ok_frames_beyond_3_sigma": sum(_beyond_3_sigma(run, ds.select(n).truth().frames["offset_true"])
                                                  for n, run in runs.items()),
                  "frames_to_converge": {n: e["frames_to_converge"] for n, e in ev_on["targets"].items()}}
    # integrity on the clean city (every spoofed verdict a false alarm), judged on the serial runs
    t0 = time.perf_counter()
    dcfg = DetectConfig(sync=cfg)
    det = detect_targets(ds, ctx.tmp / "out_detect", dcfg, sync_runs=serial)
    wall_detect = time.perf_counter() - t0
    judged = {n: d["counts"] for n, d in det.items()}
    detect = {"wall_s": wall_detect, "frames": sum(sum(c.values()) for c in judged.values()),
              "false_alarms": sum(c["spoofed"] for c in judged.values()),
              "unverifiable": sum(c["unverifiable"] for c in judged.values()),
              "alpha": dcfg.integrity.alpha,
              "per_target": {n: {"counts": d["counts"], "judged_by_reference": d["frames_judged_by_reference"],
                                 "flagged_by_test": {k: v for k, v in d["frames_flagged_by_test"].items() if v}}
                             for n, d in det.items()}}
    per_target = {}
    for name, run in serial.items():
        e = ev["targets"][name]
        truth = ds.select(name).truth().frames["offset_true"]
        per_target[name] = {"frames": len(run.rows), "sync_s": run.info["sync_s"],
                            "status_counts": run.summary()["status_counts"],
                            "offset_rmse_ms": e["offset_ms_after_convergence"]["rmse"],
                            "offset_rmse_ms_all_frames": e["offset_ms_all_frames"]["rmse"],
                            "frames_to_converge": e["frames_to_converge"], "offset_nees": e["nees_offset_mean"],
                            "position_rmse_m": e["translation_m"]["rmse"], **_crossings(run, truth)}
    n_frames = sum(p["frames"] for p in per_target.values())
    per_frame_s = [p["sync_s"] / p["frames"] for p in per_target.values()]
    n_sweeps = sum(len(r) for r in ds.references)
    return {
        "seed": seed, "frames_per_target": frames, "references": len(ds.references), "targets": len(ds.targets),
        "target_frames": n_frames, "wall_s": wall, "identical_to_serial": identical,
        "throughput_frames_per_s": {k: n_frames / v for k, v in wall.items()},
        "reference_model_s": float(np.median(ctx.samples["reference_models"])),
        "reference_model_mb": model_bytes / 1e6,
        "reference_model_mb_per_reference": model_bytes / 1e6 / len(ds.references),
        "target_frame_file_kb_median": float(np.median(frame_bytes)) / 1e3,
        "stream_s_per_frame": {"median": float(np.median(per_frame_s)), "max": float(np.max(per_frame_s))},
        "reference_model_mb_per_sweep": model_bytes / 1e6 / n_sweeps,
        "offset_rmse_ms": ev["offset_rmse_ms"], "offset_rmse_ms_all_frames": ev["offset_rmse_ms_all_frames"],
        "ok_frames": sum(r.status == "ok" for run in serial.values() for r in run.rows),
        "ok_frames_beyond_3_sigma": sum(_beyond_3_sigma(run, ds.select(n).truth().frames["offset_true"])
                                        for n, run in serial.items()),
        "online": online,
        "detect": detect,
        "per_target": per_target,
    }


def fleet_markdown(results: dict) -> str:
    e = results.get("benchmarks", {}).get("fleet.city", {}).get("metrics")
    if not e or "wall_s" not in e:
        return ""
    lines = [f"City seed {e['seed']}: {e['references']} references, {e['targets']} targets x "
             f"{e['frames_per_target']} frames ({e['target_frames']} target frames).", "",
             "| run | wall s | target frames / s | identical to serial |", "|---|---|---|---|"]
    for k, v in e["wall_s"].items():
        lines.append(f"| {k} | {v:.1f} | {e['throughput_frames_per_s'][k]:.2f} | "
                     f"{e['identical_to_serial'].get(k, '-')} |")
    o, a = e["offset_rmse_ms"], e["offset_rmse_ms_all_frames"]
    lines += ["", f"Offset RMSE over targets, after convergence: median {o['median']:.2f} ms, "
                  f"worst {o['worst']:.2f} ms ({o['worst_target']}; never converged: "
                  f"{', '.join(o['targets_without_frames']) or 'none'}); all frames: median {a['median']:.2f} ms, "
                  f"worst {a['worst']:.2f} ms ({a['worst_target']}).", "",
              "| target | frames | status | converged after | offset RMSE ms (converged / all) | NEES | "
              "accepted matches by reference | reference changes (error before -> after, ms) |",
              "|---|---|---|---|---|---|---|---|"]
    for name, p in e["per_target"].items():
        ch = "; ".join(f"{c['from']}->{c['to']} @{c['frame']}: {c['error_before_ms']:.1f}->{c['error_after_ms']:.1f}"
                       for c in p["reference_changes"]) or "-"
        lines.append(f"| {name} | {p['frames']} | {p['status_counts']} | {p['frames_to_converge']} | "
                     f"{p['offset_rmse_ms']:.1f} / {p['offset_rmse_ms_all_frames']:.1f} | {p['offset_nees']:.2f} | "
                     f"{p['matches_by_reference']} | {ch} |")
    lines += ["", f"Frames reported ok with an offset error beyond 3 sigma: {e['ok_frames_beyond_3_sigma']} of "
                  f"{e['ok_frames']} (offline)."]
    on = e.get("online")
    if on:
        oo, oa = on["offset_rmse_ms"], on["offset_rmse_ms_all_frames"]
        lines += ["", f"Online (every target's stream serially, {e['wall_s']['serial_online']:.1f} s): offset RMSE "
                      f"after convergence median {oo['median']:.2f} ms, worst {oo['worst']:.2f} ms "
                      f"({oo['worst_target']}; never converged: {', '.join(oo['targets_without_frames']) or 'none'}); "
                      f"all frames median {oa['median']:.2f} ms, worst {oa['worst']:.2f} ms ({oa['worst_target']}); "
                      "frames to converge "
                      f"{on['frames_to_converge']}; ok frames beyond 3 sigma {on['ok_frames_beyond_3_sigma']} of "
                      f"{on['ok_frames']}."]
    d = e.get("detect")
    if d:
        lines += ["", f"Detect on the clean city (offline, self-calibrated nulls, alpha {d['alpha']:g}; "
                      f"{d['wall_s']:.1f} s for every target): false alarms {d['false_alarms']} of {d['frames']} "
                      f"frames, unverifiable {d['unverifiable']}. Frames judged per reference (the one that "
                      "observes the most of each frame) and the tests that flagged:", "",
                  "| target | verdicts | judged by | flagged by |", "|---|---|---|---|"]
        for name, p in d["per_target"].items():
            lines.append(f"| {name} | {p['counts']} | {p['judged_by_reference']} | {p['flagged_by_test'] or '-'} |")
    # capacity plan from the measured figures (a 10 Hz target): core-seconds per frame from the one-worker Dask run
    # (one single-threaded process; the serial run uses both cores in parts), else the serial per-stream figure
    one = e["wall_s"].get("dask_1")
    s = one / e["target_frames"] if one else e["stream_s_per_frame"]["median"]
    refs, targets, hz, hour = 50, 1000, 10.0, 3600.0
    mb_hour = e["reference_model_mb_per_sweep"] * hz * hour
    lines += ["", "Capacity plan (from these figures): offline synchronisation costs "
              f"{s * 1e3:.0f} ms of one core per target frame on this machine ("
              f"{'one single-threaded Dask worker' if one else 'serial, per stream'}), so {targets} targets at "
              f"{hz:g} Hz need {targets} x {hz:g} x {s:.3f} s = **{targets * hz * s:.0f} cores** to keep up"
              + (f", and detect {d['wall_s'] / d['frames'] * 1e3:.0f} ms more per frame" if d else "")
              + ". A reference model costs "
              f"{e['reference_model_mb_per_sweep']:.2f} MB per reference sweep, **{mb_hour / 1e3:.0f} GB per "
              f"reference-hour**: the model of a whole hour does not fit a worker ({refs} references: "
              f"{refs * mb_hour / 1e6:.1f} TB); it has to be built and held per time window (issue 16: not done), and "
              "a worker needs only the references its targets pass. Per target frame a worker reads one frame file "
              f"({e['target_frame_file_kb_median']:.0f} kB median, npz, from the shared file system) and returns one "
              "row (~200 bytes); the models cross the network once per worker (scatter)."]
    return "\n".join(lines) + "\n"


@benchmark("fleet.city", "every target of a simulated city (several references), serially and on Dask: identical "
           "results, throughput against workers, per-stream cost, reference model size", report=fleet_markdown)
def _(ctx: BenchContext) -> dict:
    seed = ctx.seeds[0] if ctx.seeds else EVAL_SEED
    return fleet_city(ctx, seed, ctx.frames or (10 if ctx.quick else 40))
