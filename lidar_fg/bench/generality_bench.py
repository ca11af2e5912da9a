"""Generality: many evaluation seeds per scenario, offline and online sync and clean-data detect (and the paper's
method on the same data), scored against truth; per scenario the median and the worst seed of every figure, and
which seeds fail and how.

    lidar-fg bench 'generality.*' --out benchmarks/results/generality            # 10 seeds x 40 frames each
    lidar-fg bench generality.street --seeds 1001-1003 --frames 40 --out /tmp/g  # a subset
    lidar-fg bench 'generality.*' --quick                                        # 3 seeds x 40 frames

Seeds come from the evaluation range only (:mod:`lidar_fg.bench.seeds`: no fitted or development seed is
reported). With ``--out``, each seed's record is saved as it finishes (``OUT/<scenario>/seed_<n>.json``) and
reused by a rerun of the same code state, so an interrupted run goes on where it stopped. The targets are
those of ``docs/design.md`` section 8; a seed *fails* a target when its figure misses it, is *lost* when its
clock is (offset RMSE over all frames above :data:`LOST_MS` or under half the frames assigned) without saying so
(a run whose frames are mostly not ``ok`` and whose sigmas cover the errors had no shared evidence and said so:
:func:`honest_without_evidence`), and a frame is
*confidently wrong* when it is ``ok`` with an offset error above :data:`WRONG_MS` and above 4 sigma. Offset
figures (RMSE, NEES) are over all frames (online: from frame :data:`ONLINE_SKIP` on, or from half way in a
shorter run), converged or not.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lidar_fg.bench.registry import BenchContext, benchmark, code_state, kept_or_run
from lidar_fg.bench.seeds import check_evaluation_seed, evaluation_seeds
from lidar_fg.errors import ConfigError
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.io.outputs import read_integrity_csv, read_sync_csv
from lidar_fg.io.truth import read_scene
from lidar_fg.metrics.evaluate import evaluate_run
from lidar_fg.sim.scenarios import SCENARIOS

MODES = ("offline", "online", "paper")  # fg offline (with clean-data detect), fg online, the paper's method
ALPHAS = ("0.001", "0.01", "0.05", "0.1")
DEFAULT_SEEDS, DEFAULT_FRAMES = 10, 40  # 10 seeds x 3 modes: 13-52 min per scenario, two runs sharing 2 cores
QUICK_SEEDS, QUICK_FRAMES = 3, 40
NEES_CAP = 1e12  # NEES are written at most this (a zero sigma would give inf, which strict JSON cannot hold)
LOST_MS = 50.0  # offset RMSE over all frames (ms) beyond which a seed has lost the clock (half a 10 Hz period)
WRONG_MS = 10.0  # an ``ok`` frame this far off (ms) and beyond 4 sigma is confidently wrong
COVER_SIGMAS = 3.0  # an offset error within this many sigmas is covered by its sigma
HONEST_COVERED = 0.9  # covered fraction of a run with mostly non-ok frames that counts as honest, not lost
ONLINE_SKIP = 30  # online figures from this frame on (design: within 1.5x of offline after 30 frames)
#: design targets (docs/design.md section 8)
TARGETS = {
    "offset_rmse_ms": {"same_pattern": 2.0, "cross_pattern": 5.0, "online_factor": 1.5},
    "assignment": 1.0,
    "nees": (0.5, 2.0),
    "position_rmse_m": {"mobile": 0.05, "fixed": 0.01},
    "rotation_rmse_deg": 0.3,
    "far_factor": 2.0,
}


# ------------------------------------------------------------------------------------------------ one seed
def describe(ds: Dataset) -> dict:
    """What was drawn for this seed (scanner models, patterns, rates, target motion and navigation)."""
    ref, tgt = ds.reference.info, ds.target.info
    scene = read_scene(ds.root / "truth")
    models = scene.get("models", {})  # the simulator's short model names
    return {
        "reference": f"{models.get('reference', ref.model)} ({ref.pattern}, {ref.rate_hz:g} Hz)",
        "target": f"{models.get('target', tgt.model)} ({tgt.pattern}, {tgt.rate_hz:g} Hz)",
        "same_pattern": ref.pattern == tgt.pattern,
        "target_mobile": scene.get("T_world_target") is None,
        "rig": scene.get("rig_kind"),
        "gnss": ds.target.gnss is not None and len(ds.target.gnss) > 0,
        "initial_pose": tgt.T_world_sensor is not None,
        "actors": scene.get("n_actors"),
        "clock_steps": len(scene.get("clock", {}).get("steps", [])),
    }


def _offset_errors(ds: Dataset, out: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = read_sync_csv(out / "sync.csv")
    err = (rows["offset"] - ds.truth().frames["offset_true"]) * 1e3
    return err, rows["offset_sigma"] * 1e3, np.array([s == "ok" for s in rows["status"]])


def score(ds: Dataset, out: Path, mode: str) -> dict:
    """The figures of one sync (or detect) output folder against truth."""
    ev = evaluate_run(ds.root, out)
    err, sig, ok = _offset_errors(ds, out)
    skip = min(ONLINE_SKIP, len(err) // 2) if mode == "online" else 0  # short runs: from half way
    e, z2 = err[skip:], ((err / sig) ** 2)[skip:]  # offset NEES over the scored frames, converged or not
    fin = np.isfinite(e)
    wrong = ok & np.isfinite(err) & (np.abs(err) > WRONG_MS) & (np.abs(err) > 4 * sig)
    z2 = np.minimum(z2, NEES_CAP)  # a zero sigma: a huge but finite NEES, which strict JSON keeps
    rec = {
        # over the scored frames that have an offset (the paper's method leaves unassigned frames without one;
        # ``offset_coverage`` says how many, and assignment counts them as not assigned)
        "offset_rmse_ms": float(np.sqrt(np.mean(e[fin] ** 2))) if fin.any() else float("nan"),
        "offset_coverage": float(fin.mean()) if len(fin) else float("nan"),
        "offset_p95_ms": float(np.percentile(np.abs(e[fin]), 95)) if fin.any() else float("nan"),
        "offset_median_ms": float(np.median(e[fin])) if fin.any() else float("nan"),
        "scored_from_frame": skip,
        "frames_to_converge": ev["frames_to_converge"],
        "assignment": ev["frame_assignment_rate"],
        "assignment_ok_frames": ev["frame_assignment_rate_ok_frames"],
        "ok_fraction": ev["status_ok_fraction"],
        "nees_offset": float(np.mean(z2[np.isfinite(z2)])) if np.isfinite(z2).any() else float("nan"),
        "nees_pose": min(ev["nees_pose_per_dof_mean"], NEES_CAP),
        "position_rmse_m": ev["translation_m"]["rmse"],
        "rotation_rmse_deg": ev["rotation_deg"]["rmse"],
        "confidently_wrong_frames": int(wrong.sum()),
        # per frame, so that a later version can re-score a kept record without rerunning it
        "per_frame": {"offset_error_ms": np.round(err, 4).tolist(), "offset_sigma_ms": np.round(sig, 4).tolist(),
                      "ok": ok.astype(int).tolist()},
    }
    if "integrity" in ev:  # clean data: every verdict frame is clean
        ig = ev["integrity"]
        verdict = read_integrity_csv(out / "integrity.csv")["verdict"]
        rec["clean_frames"] = ig["clean_frames"]
        rec["verdict_frames"] = int(np.sum(verdict != "unverifiable"))
        rec["far_at"] = {a: ig["false_alarm_rate_at"].get(a, float("nan")) for a in ALPHAS}
        rec["false_alarms_at_alpha"] = ig["false_alarms"]
    return rec


def shortfalls(rec: dict, scene: dict, mode: str, offline: dict | None = None) -> list[str]:
    """The design targets one seed's figures miss, each with its number. Online: within 1.5x of the same seed's
    offline RMSE (``offline``), and never more than 1.5x the offline target."""
    if "error" in rec:
        return [f"crashed: {rec['error']}"]
    t = TARGETS
    out = []
    lim = t["offset_rmse_ms"]["same_pattern" if scene["same_pattern"] else "cross_pattern"]
    if mode == "online":
        base = _f(offline.get("offset_rmse_ms")) if offline and "error" not in offline else float("nan")
        lim = t["offset_rmse_ms"]["online_factor"] * (min(base, lim) if np.isfinite(base) else lim)
    if not rec["offset_rmse_ms"] <= lim:
        out.append(f"offset RMSE {_f(rec['offset_rmse_ms']):.1f} ms > {lim:.3g}")
    if not rec["offset_coverage"] >= 1.0:
        out.append(f"offsets for {100 * rec['offset_coverage']:.0f} % of the frames")
    if not rec["assignment"] >= t["assignment"]:
        out.append(f"assignment {100 * rec['assignment']:.0f} % < 100")
    lo, hi = t["nees"]
    for k in ("nees_offset", "nees_pose"):
        if not lo <= rec[k] <= hi:
            out.append(f"{k.replace('_', ' ')} {rec[k]:.2f} outside [{lo}, {hi}]")
    plim = t["position_rmse_m"]["mobile" if scene["target_mobile"] else "fixed"]
    if not rec["position_rmse_m"] <= plim:
        out.append(f"position RMSE {100 * rec['position_rmse_m']:.1f} cm > {100 * plim:g}")
    if not rec["rotation_rmse_deg"] <= t["rotation_rmse_deg"]:
        out.append(f"rotation RMSE {rec['rotation_rmse_deg']:.2f} deg > {t['rotation_rmse_deg']}")
    if rec["confidently_wrong_frames"]:
        out.append(f"{rec['confidently_wrong_frames']} confidently wrong frames")
    return out


def covered_fraction(rec: dict) -> float:
    """Fraction of the scored frames whose offset error lies within 3 sigma (a missing offset or sigma: not
    covered), from the record's per-frame errors."""
    pf = rec.get("per_frame")
    if not pf:
        return float("nan")
    skip = rec.get("scored_from_frame", 0)
    err = np.array([_f(x) for x in pf["offset_error_ms"]])[skip:]
    sig = np.array([_f(x) for x in pf["offset_sigma_ms"]])[skip:]
    covered = np.isfinite(err) & np.isfinite(sig) & (np.abs(err) <= COVER_SIGMAS * sig)
    return float(np.mean(covered)) if len(err) else 0.0


def honest_without_evidence(rec: dict) -> bool:
    """The recording held too little shared evidence and the run said so: most frames not ``ok`` and nearly
    every offset inside its 3-sigma band (issue 13: then the target is honesty, not accuracy)."""
    return "error" not in rec and rec.get("ok_fraction", 1.0) < 0.5 and covered_fraction(rec) >= HONEST_COVERED


def is_lost(rec: dict) -> bool:
    """The clock is lost: offset RMSE above :data:`LOST_MS` or under half the frames assigned, unless the run
    said so itself (:func:`honest_without_evidence`)."""
    if "error" in rec:
        return True
    return not honest_without_evidence(rec) and (not _f(rec["offset_rmse_ms"]) <= LOST_MS
                                                 or not _f(rec["assignment"]) >= 0.5)


def run_seed(scenario: str, seed: int, frames: int, work: Path, modes: tuple[str, ...] = MODES) -> dict:
    """Simulate one seed, run offline detect (its sync is the offline sync), online sync and the paper's method
    (``modes``: a subset), score each."""
    from lidar_fg.integrity import DetectConfig, detect, write_detect_outputs
    from lidar_fg.sim import simulate
    from lidar_fg.sync import SyncConfig, synchronise, write_outputs

    check_evaluation_seed(scenario, seed)
    t0 = time.perf_counter()
    rec: dict = {"scenario": scenario, "seed": seed, "frames": frames, "code": code_state()}
    try:
        ds = load_dataset(simulate(scenario, out=work / "dataset", frames=frames, seed=seed, progress=False))
        rec["scene"] = describe(ds)
    except Exception as e:  # the simulator failed on this seed: every mode is a crash of that seed
        err = {"error": f"simulate: {type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=6)}
        rec["scene"] = {"reference": "?", "target": "?", "same_pattern": False, "target_mobile": False, "gnss": False}
        for mode in modes:
            rec[mode] = {**err, "fails": [f"crashed: {err['error']}"], "lost": True}
        rec["wall_s"] = {"simulate": time.perf_counter() - t0}
        return rec
    rec["wall_s"] = {"simulate": time.perf_counter() - t0}
    for mode in modes:
        t1 = time.perf_counter()
        out = work / mode
        try:
            if mode == "offline":  # clean-data detect: its sync is the offline sync, its verdicts the FAR
                write_detect_outputs(out, detect(ds, DetectConfig()))
            elif mode == "online":
                write_outputs(out, synchronise(ds, mode="online", method="fg", cfg=SyncConfig()))
            else:  # the paper's method on the same data, as every benchmark reports it beside ours
                write_outputs(out, synchronise(ds, mode="offline", method="paper", cfg=SyncConfig()))
            rec[mode] = score(ds, out, mode)
        except Exception as e:  # a crash is a result of this benchmark, not the end of it
            rec[mode] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=6)}
        rec[mode]["fails"] = shortfalls(rec[mode], rec["scene"], mode, rec.get("offline"))
        rec[mode]["lost"] = is_lost(rec[mode])
        rec["wall_s"][mode] = time.perf_counter() - t1
    return rec


# ------------------------------------------------------------------------------------------------ summary
_WORST = {"offset_rmse_ms": max, "offset_p95_ms": max, "assignment": min, "position_rmse_m": max,
          "rotation_rmse_deg": max, "confidently_wrong_frames": max, "frames_to_converge": max}


def _f(x: float | None) -> float:
    """A figure read back from strict JSON (null: NaN or inf when written)."""
    return float("nan") if x is None else float(x)


def _nees_badness(x: float) -> float:
    """Distance from 1 in log terms; a missing NEES (NaN: no sigma anywhere) is not judged worse than any."""
    if np.isnan(x):
        return -1.0
    return abs(np.log(x)) if 0 < x < np.inf else np.inf


def summarise(records: list[dict]) -> dict:
    """Per mode: median and worst seed of each figure, lost seeds, the failing seeds and why, pooled FAR."""
    out: dict = {"seeds": [r["seed"] for r in records], "frames": records[0]["frames"] if records else 0}
    for mode in (m for m in MODES if records and all(m in r for r in records)):  # the modes every seed ran
        ok = [r for r in records if "error" not in r[mode]]
        m: dict = {"seeds_run": len(records), "crashed": [r["seed"] for r in records if "error" in r[mode]],
                   "lost": [r["seed"] for r in records if is_lost(r[mode])],
                   "honest_no_evidence": [r["seed"] for r in records if honest_without_evidence(r[mode])],
                   "meets_all_targets": [r["seed"] for r in records if not r[mode]["fails"]],
                   "fails": {str(r["seed"]): r[mode]["fails"] for r in records if r[mode]["fails"]}}
        for k, pick in _WORST.items():
            # a missing figure (null: no finite estimate) is the worst there is
            vals = [(_f(r[mode][k]), r["seed"]) for r in ok]
            vals = [(v if np.isfinite(v) else (np.inf if pick is max else -np.inf), s) for v, s in vals]
            if vals:
                worst = pick(vals, key=lambda v: v[0])
                m[k] = {"median": float(np.median([v for v, _ in vals])), "worst": float(worst[0]),
                        "worst_seed": worst[1]}
        for k in ("nees_offset", "nees_pose"):  # worst = farthest from 1 (either way)
            vals = [(_f(r[mode][k]), r["seed"]) for r in ok]
            fin = [v for v, _ in vals if np.isfinite(v)]
            if vals:
                worst = max(vals, key=lambda v: _nees_badness(v[0]))
                m[k] = {"median": float(np.median(fin)) if fin else float("nan"), "worst": float(worst[0]),
                        "worst_seed": worst[1]}
        if mode == "offline" and ok:
            n = sum(r[mode]["verdict_frames"] for r in ok)
            m["verdict_frames"] = n
            m["far_pooled"] = {a: float(np.nansum([_f(r[mode]["far_at"][a]) * r[mode]["verdict_frames"] for r in ok])
                                        / n) if n else float("nan") for a in ALPHAS}
            m["far_worst"] = {a: max(((_f(r[mode]["far_at"][a]), r["seed"]) for r in ok),
                                     key=lambda v: v[0] if np.isfinite(v[0]) else -1.0) for a in ALPHAS}
            f = TARGETS["far_factor"]  # pooled over the seeds: within a factor 2 of alpha (conservative too)
            m["far_misses"] = [f"FAR {100 * m['far_pooled'][a]:.2g} % at alpha {a} outside [{100 * float(a) / f:g}, "
                               f"{100 * float(a) * f:g}] % (pooled over {n} frames)" for a in ALPHAS
                               if not float(a) / f <= m["far_pooled"][a] <= float(a) * f]
        out[mode] = m
    return out


def run_generality(ctx: BenchContext, scenario: str) -> dict:
    """The benchmark body: seeds and frames from ``ctx`` (``--seeds``, ``--frames``, ``--quick``)."""
    from tqdm import tqdm

    seeds = ctx.seeds or evaluation_seeds(QUICK_SEEDS if ctx.quick else DEFAULT_SEEDS)
    frames = ctx.frames or (QUICK_FRAMES if ctx.quick else DEFAULT_FRAMES)
    modes = tuple(m for m in MODES if m in ctx.modes) if ctx.modes else MODES  # offline first: online is judged by it
    if unknown := sorted(set(ctx.modes) - set(MODES)):
        raise ConfigError(f"generality modes are {', '.join(MODES)}; got {', '.join(unknown)}")
    for s in seeds:  # refuse before any work
        check_evaluation_seed(scenario, s)
    keep = ctx.keep / scenario if ctx.keep is not None else None
    code = code_state()
    records = []
    for seed in tqdm(seeds, desc=f"generality {scenario}", unit="seed"):
        rec, reused = kept_or_run(keep / f"seed_{seed}.json" if keep is not None else None, frames,
                                  lambda s=seed: run_seed(scenario, s, frames, ctx.tmp / f"{scenario}_s{s}", modes),
                                  lambda old: all(m in old for m in modes))
        if not reused:
            ctx.add("seed", sum(rec["wall_s"].values()))
        records.append(rec)
    summary = summarise(records)
    summary["scenario"] = scenario
    summary["code"] = code
    summary["targets"] = TARGETS
    summary["per_seed"] = {str(r["seed"]): {"scene": r["scene"], **{
        mode: {k: v for k, v in r[mode].items() if k not in ("traceback", "fails", "per_frame")} for mode in MODES
        if mode in r}}
        for r in records}
    return summary


# ------------------------------------------------------------------------------------------------ table
def _cell(m: dict, k: str, fmt: str, scale: float = 1.0) -> str:
    if k not in m:
        return "–"
    d = m[k]
    return f"{fmt.format(_f(d['median']) * scale)} / {fmt.format(_f(d['worst']) * scale)} (s{d['worst_seed']})"


def _generality_modes(results: dict) -> Iterator[tuple[dict, str, dict]]:
    """(scenario metrics, mode, that mode's summary) of every generality benchmark that ran; a benchmark that
    failed as a whole yields ({"scenario": name, "error": ...}, "", {})."""
    for name, e in results["benchmarks"].items():
        if not name.startswith("generality."):
            continue
        if "error" in e:
            yield {"scenario": name.split(".", 1)[1], "error": e["error"]}, "", {}
            continue
        for mode in MODES:
            if mode in e["metrics"]:
                yield e["metrics"], mode, e["metrics"][mode]


def table_markdown(results: dict) -> str:
    """The README table from a ``bench.json`` holding generality results (median / worst seed per cell)."""
    rows = ["| scenario | mode | seeds | lost | no evidence, said so | meet all targets | offset RMSE ms "
            "| assignment % | offset NEES | pose NEES | position cm | rotation deg "
            "| FAR at 0.001 / 0.01 / 0.05 / 0.1 (pooled) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s, mode, m in _generality_modes(results):
        if "error" in s:
            rows.append(f"| {s['scenario']} | – | ERROR: {s['error']} |" + " |" * 10)
            continue
        far = " / ".join(f"{100 * _f(m['far_pooled'][a]):.1f} %" for a in ALPHAS) if "far_pooled" in m else "–"
        if "far_pooled" in m:
            far += f" of {m['verdict_frames']}"
        rows.append(
            f"| {s['scenario']} | {mode} | {m['seeds_run']} × {s['frames']} | {len(m['lost'])} "
            f"| {len(m.get('honest_no_evidence', []))} | {len(m['meets_all_targets'])} "
            f"| {_cell(m, 'offset_rmse_ms', '{:.1f}')} "
            f"| {_cell(m, 'assignment', '{:.0f}', 100)} | {_cell(m, 'nees_offset', '{:.2g}')} "
            f"| {_cell(m, 'nees_pose', '{:.2g}')} | {_cell(m, 'position_rmse_m', '{:.1f}', 100)} "
            f"| {_cell(m, 'rotation_rmse_deg', '{:.2f}')} | {far} |")
    return "\n".join(rows) + "\n"


def failures_markdown(results: dict) -> str:
    """Which seeds fail and how (lost seeds and crashes first)."""
    lines = []
    for s, mode, m in _generality_modes(results):
        if "error" in s:
            lines.append(f"- {s['scenario']}: the benchmark failed: {s['error']}")
            continue
        if mode == MODES[0] and s.get("seeds_not_run"):  # an interrupted run summarised from its kept records
            lines.append(f"- {s['scenario']}: seeds not run: {', '.join(map(str, s['seeds_not_run']))}")
        for miss in m.get("far_misses", []):
            lines.append(f"- {s['scenario']} {mode}: {miss}")
        lost = [k for k in m["fails"] if int(k) in m["lost"]]
        for seed in lost + [k for k in m["fails"] if k not in lost]:  # lost seeds (and crashes) first
            scene = s["per_seed"][seed]["scene"]
            tag = "LOST " if seed in lost else ("NO EVIDENCE, SAID SO " if int(seed) in m.get("honest_no_evidence", [])
                                                   else "")
            lines.append(f"- {s['scenario']} {mode} seed {seed} {tag}({scene['reference']} vs {scene['target']}"
                         f"{', mobile' if scene['target_mobile'] else ', fixed'}"
                         f"{'' if scene['gnss'] or not scene['target_mobile'] else ', no GNSS'}): "
                         + "; ".join(m["fails"][seed]))
    return "\n".join(lines) + "\n"


def readme_section(paths: list[Path], root: Path) -> str:
    """The README's generality section from kept ``bench.json`` files: per file its code state, machine and
    settings, then one table over all of them and the failing seeds."""
    merged: dict = {"benchmarks": {}}
    src = []
    for p in paths:
        res = json.loads(Path(p).read_text())
        mine = {k: v for k, v in res["benchmarks"].items() if k.startswith("generality.")}
        twice = sorted(set(mine) & set(merged["benchmarks"]))
        if twice:
            raise ValueError(f"{p}: {', '.join(twice)} already in another kept result: keep one run per scenario")
        merged["benchmarks"].update(mine)
        names = ", ".join(k.split(".", 1)[1] for k in res["benchmarks"] if k.startswith("generality."))
        src.append(f"- `{Path(p).relative_to(root)}`: {names}; code {res['code']}, {res['date']}"
                   + (" (quick)" if res["quick"] else "") + f"; {res['machine']}")
    if not src:
        return "No generality results kept yet.\n"
    return ("\n".join(src) + "\n\n" + table_markdown(merged) + "\nSeeds that miss a target, and how:\n\n"
            + failures_markdown(merged))


def generality_markdown(results: dict) -> str:
    """bench.md's generality section: the table and the failing seeds."""
    return ("## Generality (median / worst seed)\n\n" + table_markdown(results)
            + "\n### Seeds that miss a target, and how\n\n" + failures_markdown(results))


for _name in (n for n in SCENARIOS if n != "city"):  # city has many targets: the fleet benchmark (fleet.city)
    def _make(name: str):
        def body(ctx: BenchContext) -> dict:
            return run_generality(ctx, name)
        return body

    benchmark(f"generality.{_name}", f"generality: {_name}, evaluation seeds x offline/online sync + clean detect",
              report=generality_markdown)(_make(_name))
