"""Calibrated false alarms (issue 15 item 2): nulls fitted on one clean recording, judged on another.

    lidar-fg bench calibration.rooftop --seeds 1001-1004 --frames 40 --out benchmarks/results/calibration

Per evaluation seed the scenario is simulated for twice ``frames`` target sweeps and cut in two: the first half
is the clean calibration recording (``lidar-fg calibrate``), the second half the recording judged (same rig and
layout, a later time: the actors elsewhere, the clock drifted on). The second half is judged twice, with the
calibration (``detect --calibration``) and self-calibrated (the nulls fitted on itself), on the same sync run.
Every frame is clean, so every ``spoofed`` verdict is a false alarm; the false-alarm rate at each alpha in
:data:`ALPHAS` is the share of the judged frames (verdict not ``unverifiable``) whose frame p-value is at or
below it, pooled over the seeds and per seed. Target: within a factor 2 of alpha at every alpha.
"""

from __future__ import annotations

import shutil
import time
import traceback
from pathlib import Path

from lidar_fg.bench.registry import BenchContext, benchmark, code_state, kept_or_run
from lidar_fg.bench.seeds import check_evaluation_seed, evaluation_seeds
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.rates import false_alarm_rate_at

ALPHAS = (0.001, 0.01, 0.05, 0.1)
SCENARIOS = ("rooftop", "street")


def cut_target(src: Path, dst: Path, first: int, stop: int) -> Path:
    """A copy of the dataset ``src`` at ``dst`` whose target keeps only its frames ``first..stop-1`` (the reference,
    GNSS and AHRS whole; ``truth/`` left out: it is per frame of the whole recording)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth"))
    frames = sorted((dst / "target" / "frames").iterdir(), key=lambda p: int(p.stem))
    for k, f in enumerate(frames):
        if not first <= k < stop:
            f.unlink()
    return dst


def false_alarm_rates(rows) -> dict:
    """Judged frames (a verdict other than unverifiable) and, per alpha, how many of them have p <= alpha (every
    frame is clean): the counts behind :func:`lidar_fg.metrics.rates.false_alarm_rate_at`, so that seeds pool."""
    verdict = [r.verdict for r in rows]
    judged = sum(v != "unverifiable" for v in verdict)
    rate = false_alarm_rate_at([r.p_value for r in rows], verdict, [True] * len(rows), ALPHAS)
    return {"judged": judged, "flagged": {str(a): round(rate[str(a)] * judged) if judged else 0 for a in ALPHAS}}


def run_seed(scenario: str, seed: int, frames: int, work: Path) -> dict:
    from lidar_fg.integrity import detect, fit_calibration
    from lidar_fg.integrity.calibration import load_calibration, save_calibration
    from lidar_fg.sim import simulate

    check_evaluation_seed(scenario, seed)
    rec: dict = {"scenario": scenario, "seed": seed, "frames": frames, "code": code_state(), "wall_s": {}}
    t0 = time.perf_counter()
    try:
        root = simulate(scenario, out=work / "whole", frames=2 * frames, seed=seed, progress=False)
        calib_ds = load_dataset(cut_target(root, work / "calibration", 0, frames))
        judged_ds = load_dataset(cut_target(root, work / "judged", frames, 2 * frames))
        rec["wall_s"]["simulate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cal, fitted_on, calib_run = fit_calibration(calib_ds)
        cal, _ = load_calibration(save_calibration(work / "calib", cal, fitted_on))  # as detect --calibration reads it
        rec["wall_s"]["calibrate"] = time.perf_counter() - t0
        rec["in_sample"] = false_alarm_rates(calib_run.rows)
        t0 = time.perf_counter()
        self_run = detect(judged_ds)
        rec["self"] = false_alarm_rates(self_run.rows)
        calibrated = detect(judged_ds, sync_run=self_run.sync, calibration=cal)
        rec["calibrated"] = false_alarm_rates(calibrated.rows)
        for key, run in (("in_sample", calib_run), ("self", self_run), ("calibrated", calibrated)):
            s = run.summary()  # which tests flag, and the nulls each used
            rec[key] |= {"flagged_by_test": s["frames_flagged_by_test"], "nulls": s["calibration"]}
        rec["self_fitted"] = list(calibrated.calibration.self_fitted)
        rec["wall_s"]["detect"] = time.perf_counter() - t0
    except Exception as e:  # a crash is a result of this benchmark
        rec["error"] = f"{type(e).__name__}: {e}"
        rec["traceback"] = traceback.format_exc(limit=8)
    return rec


def pooled(records: list[dict], key: str) -> dict:
    ok = [r for r in records if key in r]
    n = sum(r[key]["judged"] for r in ok)
    return {"judged": n, **{str(a): (sum(r[key]["flagged"][str(a)] for r in ok) / n if n else float("nan"))
                            for a in ALPHAS}}


def calibration_table(results: dict) -> str:
    lines = ["| scenario | nulls | judged frames | FAR at " + " / ".join(f"{a:g}" for a in ALPHAS)
             + " | within a factor 2 of alpha |", "|---|---|---|---|---|"]
    for name, res in results.get("benchmarks", {}).items():
        m = res.get("metrics", {})
        for key, label in (("calibrated", "calibrated on the first half"), ("self", "self-calibrated"),
                           ("in_sample", "calibration half, own nulls")):
            p = m.get("pooled", {}).get(key)
            if not p or not p.get("judged"):
                continue
            rate = {a: float("nan") if p.get(str(a)) is None else float(p[str(a)]) for a in ALPHAS}  # null: NaN
            far = " / ".join(f"{100 * rate[a]:.1f} %" for a in ALPHAS)
            within = [f"{a:g}" for a in ALPHAS if a / 2 <= rate[a] <= 2 * a]
            lines.append(f"| {name.split('.')[-1]} | {label} | {p['judged']} | {far} | {', '.join(within) or 'none'} |")
    return "\n".join(lines) + "\n"


def _run(ctx: BenchContext, scenario: str) -> dict:
    seeds = ctx.seeds or evaluation_seeds(4)
    frames = ctx.frames or (20 if ctx.quick else 40)
    records = []
    for seed in seeds:
        rec, reused = kept_or_run(ctx.keep / "calibration" / scenario / f"seed_{seed}.json" if ctx.keep else None,
                                  frames, lambda s=seed: run_seed(scenario, s, frames, ctx.tmp / f"{scenario}_{s}"),
                                  reusable=lambda r: "error" not in r)
        if not reused:
            ctx.add("seed", sum(rec["wall_s"].values()))
        records.append(rec)
    return {"per_seed": records, "crashed": [r["seed"] for r in records if "error" in r],
            "pooled": {k: pooled(records, k) for k in ("calibrated", "self", "in_sample")}}


for _scenario in SCENARIOS:
    benchmark(f"calibration.{_scenario}",
              f"{_scenario}: nulls calibrated on a clean first half, false alarms on the clean second half",
              report=calibration_table)(lambda ctx, _s=_scenario: _run(ctx, _s))
