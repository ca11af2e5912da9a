"""Faults (issue 14): each fault simulated on evaluation seeds, with the recovery measured against truth.

    lidar-fg bench 'faults.*' --out benchmarks/results/faults            # every fault, 1 seed x 120 frames
    lidar-fg bench faults.ntp_step --seeds 1001-1002 --frames 120 --out /tmp/f

Each fault is a clean recording with one thing gone wrong over a window (from :data:`WINDOW_START_S` for
:data:`WINDOW_S` seconds of the target's recording); ``clean`` is the same recording without a fault, the
baseline each fault is read against (a fault that only repeats the baseline's figures did no harm):

* ``reference_outage``: the reference's frames in the window are deleted (a reference that stops recording);
* ``gnss_outage``: the target's GNSS fixes in the window are deleted (a tunnel, an urban canyon);
* ``drops``: 5 % of the target's sweeps are never written (the whole recording is the window);
* ``view_loss``: in the window the target sees nothing the reference sees: every target point within
  :data:`COVERED_VOXEL_M` of a point the reference ever returned is removed (the part of the scene only the
  target sees is kept), as when a target drives out of the reference's coverage and back;
* ``ntp_step``: the target's clock steps by :data:`NTP_STEP_S` (its reading jumps ahead) at the window's start,
  a legitimate correction by NTP, which must come out as a clock step, not as spoofing.

Per fault the offline run (``detect``, whose sync is the offline sync and whose verdicts, on clean data, are
false alarms) and the online sync are scored before, during and after the window: offset RMSE, the share
of ``ok`` frames, the share of offsets within 3 sigma of the truth, confidently wrong frames (``ok``, off by
more than 10 ms and more than 4 sigma), the recovery time (from the window's end to the first ``ok`` frame
within 3 sigma of the truth), and the false spoof verdicts at alpha = 0.01 with the binomial probability of
seeing that many from a calibrated test.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import binom

from lidar_fg.arrays import unique_keys
from lidar_fg.bench.registry import BenchContext, benchmark, code_state, kept_or_run
from lidar_fg.bench.seeds import check_evaluation_seed, evaluation_seeds
from lidar_fg.geometry import T_from_xyz_quat, transform_points
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.frames import read_frame, write_frame
from lidar_fg.io.outputs import read_integrity_csv, read_sync_csv
from lidar_fg.pipeline.basemap import neighbour_offsets, voxel_keys
from lidar_fg.sim.scenarios import ScenarioConfig, default_config

WINDOW_START_S, WINDOW_S = 4.0, 5.0  # the fault's window, seconds after the target's first frame
DEFAULT_FRAMES = 120  # 12 s at 10 Hz: 4 s before the window, 5 s in it, 3 s after
NTP_STEP_S = -0.2  # offset change of the NTP step (s): the clock's reading jumps 200 ms ahead
DROP_RATE = 0.05
COVERED_VOXEL_M = 1.0  # view_loss: target points in a voxel this size (or a neighbour) the reference returned from
ALPHA = 0.01
COVER_SIGMAS, WRONG_MS = 3.0, 10.0


@dataclass
class Fault:
    scenario: str
    describe: str
    configure: Callable[[ScenarioConfig], ScenarioConfig] = lambda c: c  # before simulating
    apply: Callable[[Path, float, float], dict] | None = None  # (dataset, t0, t1) -> what was changed
    whole_recording: bool = False  # the fault has no window (drops)


# ------------------------------------------------------------------------------------------------ faults
def _delete_reference_frames(ds: Path, t0: float, t1: float) -> dict:
    gone = [f for f in sorted((ds / "reference" / "frames").iterdir()) if t0 <= int(f.stem) * 1e-9 <= t1]
    for f in gone:
        f.unlink()
    return {"reference_frames_deleted": len(gone)}


def _delete_gnss(ds: Path, t0: float, t1: float) -> dict:
    path = ds / "target" / "gnss.csv"
    lines = path.read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if not t0 <= float(ln.split(",")[0]) <= t1]
    path.write_text("\n".join(keep) + "\n")
    return {"gnss_fixes_deleted": len(lines) - len(keep)}


def _crop_shared_view(ds: Path, t0: float, t1: float) -> dict:
    """Remove from the target frames whose true time lies in [t0, t1] every point the reference could also have
    seen (within one voxel of a reference return, world frame, from the truth poses)."""
    d = load_dataset(ds)
    T_world_ref = d.reference.info.T_world_sensor
    covered = unique_keys(np.concatenate([
        unique_keys(voxel_keys(transform_points(T_world_ref, f.points), COVERED_VOXEL_M)) for f in d.reference]))
    covered = unique_keys((covered[:, None] + neighbour_offsets(1)[None, :]).ravel())
    tf = d.truth().frames
    files = {int(p.stem): p for p in (ds / "target" / "frames").iterdir()}
    kept = removed = n_frames = 0
    for k in np.flatnonzero((tf["t_true"] >= t0) & (tf["t_true"] <= t1)):
        stamp_ns = int(d.target.stamps_ns[k])
        frame = read_frame(files[stamp_ns], stamp_ns)
        T = T_from_xyz_quat(np.array([tf[c][k] for c in "xyz"]), np.array([tf[c][k] for c in ("qx", "qy", "qz", "qw")]))
        seen = np.isin(voxel_keys(transform_points(T, frame.points), COVERED_VOXEL_M), covered)
        write_frame(files[stamp_ns], frame.select(~seen))
        kept, removed, n_frames = kept + int((~seen).sum()), removed + int(seen.sum()), n_frames + 1
    return {"frames_cropped": n_frames, "points_removed": removed, "points_kept": kept}


def _with_clock(**changes) -> Callable[[ScenarioConfig], ScenarioConfig]:
    def configure(cfg: ScenarioConfig) -> ScenarioConfig:
        return cfg.replace(clock=cfg.clock.replace(**changes))

    return configure


FAULTS: dict[str, Fault] = {
    "clean": Fault("street", "no fault: the baseline the others are read against (same seeds, same window)"),
    "reference_outage": Fault("street", f"the reference records nothing for {WINDOW_S:g} s",
                              apply=_delete_reference_frames),
    "gnss_outage": Fault("street", f"the moving car's GNSS is lost for {WINDOW_S:g} s", apply=_delete_gnss),
    "drops": Fault("street", f"{100 * DROP_RATE:g} % of the target's sweeps dropped",
                   configure=_with_clock(drop_rate=DROP_RATE), whole_recording=True),
    "view_loss": Fault("street", f"for {WINDOW_S:g} s the target sees nothing the reference sees",
                       apply=_crop_shared_view),
    # NTP corrects the clock towards the true time: a clock behind by 0.3-0.5 s is stepped 200 ms ahead (a step
    # back would make the stamps decrease, which the dataset format cannot hold)
    "ntp_step": Fault("street", f"a legitimate NTP step: the target clock jumps {-1e3 * NTP_STEP_S:g} ms ahead",
                      configure=_with_clock(offset_s=(0.3, 0.5), steps=((WINDOW_START_S, NTP_STEP_S),))),
}


# ------------------------------------------------------------------------------------------------ scoring
def score_segments(err_ms, sig_ms, ok, t, t0: float, t1: float, whole: bool) -> dict:
    """Offset figures before / during / after the window, the recovery time after it (s)."""
    err_ms, sig_ms, ok, t = (np.asarray(x) for x in (err_ms, sig_ms, ok, t))
    covered = np.isfinite(err_ms) & np.isfinite(sig_ms) & (np.abs(err_ms) <= COVER_SIGMAS * sig_ms)
    wrong = ok & np.isfinite(err_ms) & (np.abs(err_ms) > WRONG_MS) & (np.abs(err_ms) > 4 * sig_ms)
    segs = {"all": np.ones(len(t), bool)} if whole else {
        "before": t < t0, "during": (t >= t0) & (t <= t1), "after": t > t1}
    out: dict = {}
    for name, m in segs.items():
        e = err_ms[m & np.isfinite(err_ms)]
        out[name] = {
            "frames": int(m.sum()),
            "offset_rmse_ms": float(np.sqrt(np.mean(e**2))) if len(e) else float("nan"),
            "ok_fraction": float(ok[m].mean()) if m.any() else float("nan"),
            "covered_3sigma": float(covered[m].mean()) if m.any() else float("nan"),
            "confidently_wrong": int(wrong[m].sum()),
            "median_sigma_ms": float(np.nanmedian(sig_ms[m])) if m.any() and np.isfinite(sig_ms[m]).any()
            else float("nan"),
        }
    if not whole:
        after = np.flatnonzero((t > t1) & ok & covered)
        out["recovery_s"] = float(t[after[0]] - t1) if len(after) else float("nan")
    return out


def false_alarms(verdict: np.ndarray, t: np.ndarray, t0: float, t1: float) -> dict:
    """Spoofed verdicts on this clean (but faulty) recording: all frames and in the window, with the binomial
    probability of at least that many from a test calibrated at :data:`ALPHA`."""
    judged = verdict != "unverifiable"
    spoofed = verdict == "spoofed"
    n, k = int(judged.sum()), int(spoofed.sum())
    win = (t >= t0) & (t <= t1)
    return {"judged_frames": n, "spoofed": k, "far": k / n if n else float("nan"),
            "spoofed_in_window": int((spoofed & win).sum()), "judged_in_window": int((judged & win).sum()),
            "p_at_least_this_many": float(binom.sf(k - 1, n, ALPHA)) if n else float("nan"),
            "beyond_alpha": bool(n and binom.sf(k - 1, n, ALPHA) < ALPHA)}


def run_fault(name: str, seed: int, frames: int, work: Path) -> dict:
    """Simulate ``seed`` of the fault's scenario, apply the fault, run detect (offline) and online sync."""
    from lidar_fg.integrity import DetectConfig, detect, write_detect_outputs
    from lidar_fg.sim import simulate
    from lidar_fg.sync import SyncConfig, synchronise, write_outputs

    fault = FAULTS[name]
    check_evaluation_seed(fault.scenario, seed)
    rec: dict = {"fault": name, "scenario": fault.scenario, "seed": seed, "frames": frames, "code": code_state(),
                 "describe": fault.describe}
    t_start = time.perf_counter()
    root = simulate(fault.scenario, out=work / "dataset", frames=frames, seed=seed, progress=False,
                    config=fault.configure(default_config(fault.scenario)))
    tf = load_dataset(root).truth().frames
    t_first = float(tf["t_true"][0])
    t0, t1 = (t_first, float(tf["t_true"][-1])) if fault.whole_recording else (
        t_first + WINDOW_START_S, t_first + WINDOW_START_S + WINDOW_S)
    rec["window_s"] = [t0 - t_first, t1 - t_first]
    rec["applied"] = fault.apply(root, t0, t1) if fault.apply else {}
    scene = json.loads((root / "truth" / "scene.json").read_text())
    rec["clock_steps_simulated"] = len(scene.get("clock", {}).get("steps", []))
    ds = load_dataset(root)
    t = ds.truth().frames["t_true"]
    rec["wall_s"] = {"simulate": time.perf_counter() - t_start}
    for mode in ("offline", "online"):
        t_mode = time.perf_counter()
        out = work / mode
        try:
            if mode == "offline":
                write_detect_outputs(out, detect(ds, DetectConfig()))
            else:
                write_outputs(out, synchronise(ds, mode="online", cfg=SyncConfig()))
            rows = read_sync_csv(out / "sync.csv")
            err = (rows["offset"] - ds.truth().frames["offset_true"]) * 1e3
            ok = np.array([s == "ok" for s in rows["status"]])
            r = score_segments(err, rows["offset_sigma"] * 1e3, ok, t, t0, t1, fault.whole_recording)
            summary = json.loads((out / "summary.json").read_text())
            r["status_counts"] = summary.get("status_counts")
            r["ntp_steps_detected"] = summary.get("ntp_steps_detected")
            if mode == "offline":
                r["false_alarms"] = false_alarms(read_integrity_csv(out / "integrity.csv")["verdict"], t, t0, t1)
            r["per_frame"] = {"t": np.round(t - t_first, 3).tolist(), "offset_error_ms": np.round(err, 3).tolist(),
                              "offset_sigma_ms": np.round(rows["offset_sigma"] * 1e3, 3).tolist(),
                              "status": list(rows["status"])}
            rec[mode] = r
        except Exception as e:  # a crash is a result of this benchmark
            rec[mode] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=8)}
        rec["wall_s"][mode] = time.perf_counter() - t_mode
    return rec


# ------------------------------------------------------------------------------------------------ report
def _fmt(x, spec: str = ".1f") -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def _seg(x: dict) -> str:
    return f"{_fmt(x['offset_rmse_ms'])} / {_fmt(x['ok_fraction'], '.0%')}"


def fault_table(results: dict) -> str:
    """One Markdown row per fault, seed and mode."""
    lines = ["| fault | seed | mode | before: RMSE ms / ok | during: RMSE ms / ok / within 3σ / conf. wrong | "
             "after: RMSE ms / ok | recovery s | steps found | false spoof (α=0.01) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for e in results.get("benchmarks", {}).values():
        for rec in e.get("metrics", {}).get("per_seed", []):
            for mode in ("offline", "online"):
                r = rec.get(mode, {})
                if "error" in r:
                    lines.append(f"| {rec['fault']} | {rec['seed']} | {mode} | crashed: {r['error']} | | | | | |")
                    continue
                if "all" in r:
                    b = d = a = r["all"]
                else:
                    b, d, a = r["before"], r["during"], r["after"]
                fa = r.get("false_alarms")
                far = "–" if not fa else (f"{fa['spoofed']}/{fa['judged_frames']} ({fa['spoofed_in_window']} in "
                                          f"window){' beyond α' if fa['beyond_alpha'] else ''}")
                lines.append(
                    f"| {rec['fault']} | {rec['seed']} | {mode} | {_seg(b)} | {_seg(d)} / "
                    f"{_fmt(d['covered_3sigma'], '.0%')} / {d['confidently_wrong']} | {_seg(a)} | "
                    f"{_fmt(r.get('recovery_s'), '.2f')} | {r.get('ntp_steps_detected')} "
                    f"(simulated {rec['clock_steps_simulated']}) | {far} |")
    return "\n".join(lines) + "\n"


def _run(ctx: BenchContext, name: str) -> dict:
    seeds = ctx.seeds or evaluation_seeds(1)
    frames = ctx.frames or (60 if ctx.quick else DEFAULT_FRAMES)
    records = []
    for seed in seeds:
        rec, reused = kept_or_run(ctx.keep / "faults" / name / f"seed_{seed}.json" if ctx.keep else None, frames,
                                  lambda s=seed: run_fault(name, s, frames, ctx.tmp / f"{name}_{s}"))
        if not reused:
            ctx.add("fault_run", sum(rec["wall_s"].values()))
        records.append(rec)
    return {"per_seed": records}


for _name, _fault in FAULTS.items():
    benchmark(f"faults.{_name}", f"{_fault.describe} ({_fault.scenario}): recovery and false spoof verdicts",
              report=fault_table)(lambda ctx, _n=_name: _run(ctx, _n))
