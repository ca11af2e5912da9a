"""Benchmark ``integrity.pjlab``: integrity tests on real multi-LiDAR recordings (``../shared/data/real/pjlab``),
two scene families, read by :mod:`lidar_fg.io.pjlab`.

* ``real_world`` (``lidar2lidar_real_world/<scene>``): 3 road scenes, each one instant seen by three LiDARs
  on one car: ``top`` (64 rings) is the trusted reference, ``left`` and ``right`` are fixed targets.
* ``hesai`` (``lidar2lidar_hesai_scene1``): one scene seen by a Pandar64 (``p64``, the reference) and four
  PandarQT (``qt_201..204``, fixed targets) on one rig. Its files carry no time (the per-point ``timestamp``
  is all zeros): every frame gets the same nominal stamp ``NO_TIME_STAMP_NS`` and no per-point time.

The reference has ``T_world_sensor`` = identity, every target its extrinsic (refined by
:func:`lidar_fg.calib.refine_extrinsic`: ground planes, a yaw scan, G-ICP). Per scene and target, a 1-frame
dataset (reference + target, one frame each) is written, and attacked copies of it (one attack each: a
``tree`` or a ``fake_object`` pedestrian, :mod:`lidar_fg.attacks`, at positions the reference sees through,
:mod:`lidar_fg.attacks.placement`).

Every dataset goes through the ordinary pipeline: ``synchronise`` (offline fg; with one frame the clock has
nothing to match, the pose comes from the stage-d registration of the target frame against the reference
frame's base map) and ``detect``. One frame cannot calibrate the nulls, so ``detect`` gets them from outside
(:mod:`lidar_fg.integrity.folds`: ``calibrate`` on clean frames of *other* folds, ``detect(...,
calibration=...)`` on every case of the fold), under two schemes (``calibration_folds``):

* ``pooled``: leave-one-scene-out over all scenes of both families (the hesai scene is a 4th scene);
* ``per_family``: leave-one-scene-out within ``real_world``; leave-one-target-out within the single hesai
  scene (its nulls from the other three QT frames only).

The tests that can run on one frame: ``global_chi2``, ``free_space``, ``missing_return`` (time tests and
duplicates need a sequence and are left out of the family, so they do not dilute the Bonferroni level).

    cases, extr, rejected = build_cases(pjlab_root(), Path("/tmp/cases"))
    results, cals = run_folds(cases, schemes=("pooled", "per_family"))
    table = summarise_families(results[PRIMARY_SCHEME])

docs/integrity_real.md has the method and the measured table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidar_fg.attacks import attack_dataset
from lidar_fg.attacks.placement import candidate_positions, injected_ground_error
from lidar_fg.bench.registry import BenchContext, benchmark, code_state
from lidar_fg.calib.extrinsic import (
    GICP_STAGES,
    MIN_RANGE_M,
    Extrinsic,
    extrinsic_checks,
    extrinsic_spread,
    refine_extrinsic,
)
from lidar_fg.integrity.detect import detect, gather_evidence
from lidar_fg.integrity.folds import (
    PRIMARY_SCHEME,
    SCHEMES,
    SINGLE_FRAME_TESTS,
    Case,
    calibration_folds,
    fit_folds,
    fold_of,
    single_frame_config,
    sync_case,
)
from lidar_fg.io.pjlab import (
    NO_TIME_STAMP_NS,
    TARGETS,
    Scene,
    list_scenes,
    load_scene,
    pjlab_root,
    scene_specs,
    write_pair_dataset,
)
from lidar_fg.metrics.integrity import single_frame_result
from lidar_fg.metrics.rates import rate_with_ci
from lidar_fg.timing import Timings

# random streams of the attacks: fixed per (scene, target, kind, band), whatever else is built
FAMILY_STREAM = {"real_world": 0, "hesai": 3000}


# ------------------------------------------------------------------------------------------------ cases
# per target: one attack position per distance band: the farthest distance with a position the top sees through
# (visibility >= min_visibility; the best one at that distance), >= 60 deg in bearing from the other band's
TREE = {"points": 4096, "height": 5.0, "bands": ((8.0, 10.0, 12.0), (16.0, 20.0, 25.0)), "radius": 1.3,
        "min_visibility": 0.5, "min_injected": 1}
PEDESTRIAN = {"points": 60, "height": 1.7, "bands": ((4.0, 5.0, 6.0), (7.0, 8.0, 10.0, 12.0, 15.0, 20.0)),
              "radius": 0.3, "min_visibility": 0.4, "min_injected": 20}
BEARINGS = tuple(range(0, 360, 30))
MAX_GROUND_ERROR_M = 0.5  # the injector's ground (from the target's own points) vs the top's ground


def _stream_base(root: Path | None, sc: Scene) -> int:
    """First random stream of a scene's attacks: by family and the scene's place in its family's folder."""
    if sc.family != "real_world":
        return FAMILY_STREAM[sc.family]
    names = [p.name for p in list_scenes(root)] if root is not None else []
    return FAMILY_STREAM["real_world"] + 1000 * (names.index(sc.name) if sc.name in names else 0)


def build_cases(root: Path, work: Path, n_bands: int = 2, seed: int = 0, scenes: list | None = None,
                targets: tuple[str, ...] | None = None, kinds: tuple[str, ...] = ("tree", "fake_object"),
                ) -> tuple[list[Case], dict[str, Extrinsic], list[dict]]:
    """Per scene and target: the clean 1-frame dataset and attacked copies (one attack each, frame 0).
    ``scenes``: :class:`Scene` objects or folders (default: every scene of both families present);
    ``targets``: a subset of each scene's targets (default: all). Returns the cases, the extrinsics and the
    positions tried and rejected (with the reason)."""
    cases, extr, rejected = [], {}, []
    specs = scene_specs(root) if scenes is None else scenes
    for item in specs:
        if isinstance(item, Scene):
            sc = item
        elif isinstance(item, tuple):
            sc = load_scene(item[1], item[0])
        else:
            sc = load_scene(item)
        top = sc.frames[sc.reference].points
        base = _stream_base(root, sc)
        for i_tg, tg in enumerate(sc.targets):
            if targets is not None and tg not in targets:
                continue
            ex = extr[f"{sc.name}/{tg}"] = refine_extrinsic(top, sc.frames[tg].points, sc.rough[tg], seed)
            clean = write_pair_dataset(Path(work) / sc.name / tg / "clean", sc, tg, ex.T)
            cases.append(Case(sc.name, tg, "none", clean, family=sc.family))
            for kind in kinds:
                P = TREE if kind == "tree" else PEDESTRIAN
                chosen: list[dict] = []
                for i_band, band in enumerate(P["bands"][:n_bands]):
                    # the attack's random stream: fixed per (scene, target, kind, band), whatever else is built
                    stream = seed + base + 100 * i_tg + 10 * (kind == "fake_object") + i_band
                    cands = candidate_positions(top, ex.T, band, BEARINGS, P["height"], P["radius"])
                    for c in sorted(cands, key=lambda c: -c["distance"]):  # stable: best visibility first per distance
                        if c["visibility"] < P["min_visibility"]:
                            continue
                        if any(abs((c["bearing"] - o["bearing"] + 180) % 360 - 180) < 60 for o in chosen):
                            continue
                        spec = {"kind": kind, "start": 0, "end": 1, "points": P["points"],
                                "distance": c["distance"], "bearing": c["bearing"]}
                        spec.update({"height": P["height"]} if kind == "tree" else {"object": "pedestrian"})
                        dst = Path(work) / sc.name / tg / f"{kind}_{len(chosen)}"
                        attack_dataset(clean, dst, [spec], seed=stream, overwrite=True)
                        n_inj, gerr = injected_ground_error(dst, top, ex.T)
                        why = None
                        if n_inj < P["min_injected"]:
                            why = f"fewer than {P['min_injected']} points injected ({n_inj}): too few target rays hit"
                        elif abs(gerr) > MAX_GROUND_ERROR_M:
                            why = f"injector's ground {gerr:+.2f} m off the reference's ground"
                        if why:
                            rejected.append({"scene": sc.name, "family": sc.family, "target": tg, **spec,
                                             "visibility": c["visibility"], "reason": why})
                            continue
                        chosen.append(c)
                        cases.append(Case(sc.name, tg, kind, dst, spec, c["visibility"], n_inj, round(gerr, 3),
                                          sc.family))
                        break
                if len(chosen) < min(n_bands, len(P["bands"])):  # a band without any usable position
                    rejected.append({"scene": sc.name, "family": sc.family, "target": tg, "kind": kind,
                                     "reason": f"only {len(chosen)} of {min(n_bands, len(P['bands']))} bands got a "
                                               "position"})
    return cases, extr, rejected


# ------------------------------------------------------------------------------------------------ running
def analyse(case: Case, ds, run) -> dict:
    """One case: its description, then the verdict, tests and local tests against the injected points."""
    head = {"case": case.name, "family": case.family, "scene": case.scene, "target": case.target, "kind": case.kind,
            "n_injected": case.n_injected, "visibility": case.visibility, "ground_error_m": case.ground_error_m}
    return head | single_frame_result(ds, run)


def _error_row(case: Case, err: Exception) -> dict:
    """The row of a case the pipeline failed on (every input case yields one row)."""
    return {"case": case.name, "family": case.family, "scene": case.scene, "target": case.target,
            "kind": case.kind, "verdict": "error", "error": f"{type(err).__name__}: {err}", "rejected_by": [],
            "level": float("nan"), "p": {}, "n_injected": case.n_injected, "n_injected_evidence": 0,
            "visibility": case.visibility, "ground_error_m": case.ground_error_m, "n_local": 0,
            "n_local_rejected": 0, "n_attack_local": 0, "attack_local_rejected": False, "n_genuine_local": 0,
            "n_genuine_local_rejected": 0, "pose_shift_m": float("nan"), "pose_shift_deg": float("nan"),
            "evidence": {}, "local": []}


def _global_score(ev, cal, icfg) -> dict:
    """The frame's ``global_chi2`` score under its fold's calibration (mean per-point whitened residual,
    unmatched points at the cap), the fold's null mean ``a``, and the unmatched share that drives the score."""
    r = np.asarray(ev.residual_m2, float)
    u = np.minimum(np.nan_to_num(r / cal.residual_scale, nan=icfg.residual_cap), icfg.residual_cap)
    return {"global_mean_score": round(float(u.mean()), 3) if len(u) else None,
            "global_null_a": round(float(cal.global_null.a), 3) if cal.global_null is not None else None,
            "unmatched_fraction": round(float(np.mean(~np.isfinite(r))), 4) if len(r) else None}


def run_folds(cases: list[Case], cfg=None, ctx: BenchContext | None = None, echo=None,
              schemes: tuple[str, ...] = SCHEMES) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    """Every case decided under every calibration scheme (:func:`calibration_folds`): the nulls of a fold
    are fitted (``calibrate``) on its pool of clean frames only, every case of the fold, clean and attacked,
    is decided by ``detect(..., calibration=...)``. Each case is synchronised once. Returns, per scheme, one
    :func:`analyse` dict per case (in the order of ``cases``; a failed case gives an ``error`` row) and the
    calibration of each fold."""
    cfg = cfg or single_frame_config()
    icfg = cfg.integrity
    tm = ctx if ctx is not None else Timings()
    clean: dict[str, tuple] = {}
    failed: dict[str, Exception] = {}
    for c in cases:
        if c.kind == "none":
            try:
                with tm.timer("sync"):
                    ds, sync = sync_case(c, cfg)
                clean[c.name] = (c, ds, sync, gather_evidence(sync, icfg)[0])
            except Exception as e:  # noqa: BLE001  (recorded as the case's row)
                failed[c.name] = e
    folds = {sc: calibration_folds(cases, sc) for sc in schemes}
    evidence = {n: v[3] for n, v in clean.items()}
    fitted = {sc: fit_folds(folds[sc], evidence, icfg) for sc in schemes}
    cals = {sc: {k: {**cal.to_dict(), "fitted_on": pool,
                     "free_space_threshold_k_at_alpha": cal.free_null.threshold(icfg.alpha)}
                 for k, (pool, cal) in fitted[sc].items()} for sc in schemes}
    # scheme -> case -> (fold, calibration)
    cal_of = {sc: {n: (k, fitted[sc][k][1]) for n, k in fold_of(folds[sc]).items()} for sc in schemes}
    results: dict[str, list[dict]] = {sc: [] for sc in schemes}
    for c in cases:
        try:
            if c.name in failed:
                raise failed[c.name]
            if c.kind == "none":
                ds, sync = clean[c.name][1], clean[c.name][2]
            else:
                with tm.timer("sync"):
                    ds, sync = sync_case(c, cfg)
            rows = {}
            for sc in schemes:
                k, cal = cal_of[sc][c.name]
                with tm.timer("detect"):
                    run = detect(ds, cfg, sync_run=sync, calibration=cal)
                rows[sc] = {**analyse(c, ds, run), "calibration": sc, "fold": k,
                            **_global_score(run.evidence[0], cal, icfg)}
        except Exception as e:  # noqa: BLE001  (recorded as the case's row)
            rows = {sc: {**_error_row(c, e), "calibration": sc, "fold": cal_of[sc][c.name][0]} for sc in schemes}
        for sc in schemes:
            results[sc].append(rows[sc])
        if echo:
            echo(f"  {c.name}: " + "; ".join(f"{sc} {r['verdict']} {r['rejected_by']} local "
                                           f"{r['n_local_rejected']}/{r['n_local']}" for sc, r in rows.items()))
    return results, cals


def run_loso(cases: list[Case], cfg=None, ctx: BenchContext | None = None, echo=None) -> tuple[list[dict], dict]:
    """Leave-one-scene-out (the ``pooled`` scheme): the nulls for scene ``s`` are fitted on the clean frames
    of the other scenes only. Returns one :func:`analyse` dict per case and the calibration of each fold."""
    results, cals = run_folds(cases, cfg, ctx, echo, schemes=("pooled",))
    return results["pooled"], cals["pooled"]


# ------------------------------------------------------------------------------------------------ table
def _rate(k: int, n: int) -> str:
    return str(rate_with_ci(k, n))


def _median_frac(rs: list[dict], keys: tuple[str, ...]) -> float:
    rs = [r for r in rs if r["evidence"].get("points")]
    if not rs:
        return float("nan")
    return round(float(np.median([sum(r["evidence"][k] for k in keys) / r["evidence"]["points"] for r in rs])), 4)


def summarise(results: list[dict]) -> dict:
    """False alarms on the clean frames (frame and cluster level) and detections per attack kind, as k/n with
    Wilson 95 % intervals (``error`` rows count as not flagged / not detected, and are counted)."""
    clean = [r for r in results if r["kind"] == "none"]
    ok = [r for r in clean if r["evidence"].get("points")]
    out = {
        "false_alarms": {
            "frames_spoofed": _rate(sum(r["verdict"] == "spoofed" for r in clean), len(clean)),
            "frames_unverifiable": f"{sum(r['verdict'] == 'unverifiable' for r in clean)}/{len(clean)}",
            "local_tests_on_clean_frames": f"{sum(r['n_local_rejected'] for r in clean)} rejected of "
                                           f"{sum(r['n_local'] for r in clean)} run",
            "local_tests_on_clean_frames_by_test": {
                t: f"{sum(c['rejected'] for r in clean for c in r['local'] if c['test'] == t)} rejected of "
                   f"{sum(c['test'] == t for r in clean for c in r['local'])} run"
                for t in ("free_space", "missing_return")},
            "genuine_local_tests_on_attacked_frames":
                f"{sum(r['n_genuine_local_rejected'] for r in results if r['kind'] != 'none')} rejected of "
                f"{sum(r['n_genuine_local'] for r in results if r['kind'] != 'none')} run",
            "global_chi2_on_clean_frames": f"{sum('global_chi2' in r['rejected_by'] for r in clean)}/{len(clean)}",
            "global_chi2_p_on_clean_frames": sorted(round(r["p"]["global_chi2"], 4) for r in clean
                                                    if "global_chi2" in r["p"]),
        },
        "errors": sum(r["verdict"] == "error" for r in results),
        "clean_frames_evidence": {  # what the reference can say about the clean target points
            "points_median": float(np.median([r["evidence"]["points"] for r in ok])) if ok else float("nan"),
            "explained_static_or_supported_median": _median_frac(ok, ("static", "supported")),
            "verifiable_unexplained_median": _median_frac(ok, ("verifiable",)),
            "unexplained_unverifiable_median": round(float(np.median(
                [1 - sum(r["evidence"][k] for k in ("static", "supported", "verifiable")) / r["evidence"]["points"]
                 for r in ok])), 4) if ok else float("nan"),
            "residual_scale_m2_per_frame": [r["evidence"]["residual_scale"] for r in ok],
            "unmatched_fraction_per_frame": [r.get("unmatched_fraction") for r in ok],
            # global_chi2 score (unmatched points at the cap) against its fold's null mean a
            "global_score_vs_null_a_per_frame": [f"{r.get('global_mean_score')}/{r.get('global_null_a')}"
                                                 for r in ok],
        },
        "detection": {},
    }
    for kind in sorted({r["kind"] for r in results} - {"none"}):
        rs = [r for r in results if r["kind"] == kind]
        n = len(rs)
        out["detection"][kind] = {
            "frames_spoofed": _rate(sum(r["verdict"] == "spoofed" for r in rs), n),
            "injected_cluster_rejected": _rate(sum(r["attack_local_rejected"] for r in rs), n),
            "by_global_chi2": f"{sum('global_chi2' in r['rejected_by'] for r in rs)}/{n}",
            "by_free_space": f"{sum('free_space' in r['rejected_by'] for r in rs)}/{n}",
            "injected_points_median": float(np.median([r["n_injected"] for r in rs])),
        }
    return out


def summarise_families(results: list[dict]) -> dict:
    """:func:`summarise` per scene family (``real_world``, ``hesai``)."""
    fams = [f for f in ("real_world", "hesai") if any(r["family"] == f for r in results)]
    fams += sorted({r["family"] for r in results} - set(fams))
    return {f: summarise([r for r in results if r["family"] == f]) for f in fams}


def compare_schemes(results: dict[str, list[dict]]) -> dict:
    """Per scheme and family: clean frames flagged, local tests on clean frames, detections per kind."""
    out: dict = {}
    for sc, rs in results.items():
        for fam, summ in summarise_families(rs).items():
            out.setdefault(sc, {})[fam] = {
                "clean_frames_spoofed": summ["false_alarms"]["frames_spoofed"],
                "local_tests_on_clean_frames": summ["false_alarms"]["local_tests_on_clean_frames"],
                "global_chi2_p_on_clean_frames": summ["false_alarms"]["global_chi2_p_on_clean_frames"],
                **{f"{k}_spoofed": v["frames_spoofed"] for k, v in summ["detection"].items()},
            }
    return out


def rejected_summary(rejected: list[dict]) -> dict:
    """Positions tried and not used, per family and kind: counts by reason, every ground mismatch (injector
    bug) and every band left without a position."""
    out: dict = {}
    for fam in sorted({r.get("family", "real_world") for r in rejected}):
        for kind in sorted({r["kind"] for r in rejected if r.get("family", "real_world") == fam}):
            rs = [r for r in rejected if r["kind"] == kind and r.get("family", "real_world") == fam]
            few = [r for r in rs if r["reason"].startswith("fewer")]
            o = out.setdefault(fam, {})[kind] = {
                "too_few_points_injected": f"{len(few)} (at {sorted({r['distance'] for r in few})} m)"}
            for r in rs:
                if r["reason"].startswith("fewer"):
                    continue
                where = f"@{r['distance']:g}m,{r['bearing']:g}deg" if "distance" in r else ""
                o[f"{r['scene']}/{r['target']}{where}"] = r["reason"]
    return out


def case_line(r: dict) -> str:
    if r["verdict"] == "error":
        return f"error: {r['error']}"
    loc = "; ".join(f"{c['test']} k={c['k']}/{c['n']} ({c['n_points']} pts, {100 * c['injected_fraction']:.0f}% "
                    f"injected){' REJECTED' if c['rejected'] else ''}" for c in r["local"]) or "no local test"
    p = ", ".join(f"{k} p={v:.2g}" for k, v in r["p"].items())
    extra = "" if r["kind"] == "none" else (f"; {r['n_injected']} injected, visibility {r['visibility']:.2f}, "
                                            f"ground error {r['ground_error_m']:+.2f} m")
    return (f"{r['verdict']} (level {r['level']:.3g}; {p}); {loc}; pose shift {100 * r['pose_shift_m']:.1f} cm"
            f"{extra}")


def short_line(r: dict) -> str:
    if r["verdict"] == "error":
        return f"error: {r['error']}"
    p = ", ".join(f"{k} p={v:.2g}" for k, v in r["p"].items())
    return f"{r['verdict']} ({p}); local {r['n_local_rejected']}/{r['n_local']} rejected"


@benchmark("integrity.pjlab", "integrity on real PJLab multi-LiDAR data: road scenes (top = reference, "
                              "left/right = fixed targets) and the hesai scene (Pandar64 = reference, 4 PandarQT "
                              "= fixed targets); tree / fake pedestrian injected; nulls from other scenes / "
                              "targets (two schemes), alpha 0.01")
def _pjlab(ctx: BenchContext) -> dict:
    root = pjlab_root()
    if root is None:
        msg = "skipped: ../shared/data/real/pjlab is absent (real recordings are not part of the package)"
        print(f"[bench] integrity.pjlab {msg}")
        return {"skipped": msg}
    code = code_state()
    specs = scene_specs(root)
    with ctx.timer("build_cases"):
        cases, extr, rejected = build_cases(root, ctx.tmp / "cases", n_bands=1 if ctx.quick else 2, scenes=specs)
    checks = {}
    with ctx.timer("extrinsic_checks"):
        for fam, folder in specs:
            if fam == "hesai":
                sc = load_scene(folder, fam)
                checks[sc.name] = extrinsic_checks(sc.frames[sc.reference].points,
                                                   {tg: sc.frames[tg].points for tg in sc.targets},
                                                   {tg: extr[f"{sc.name}/{tg}"] for tg in sc.targets},
                                                   n_starts=2 if ctx.quick else 4)
    cfg = single_frame_config()
    results, cals = run_folds(cases, cfg, ctx, echo=print, schemes=SCHEMES)
    primary = results[PRIMARY_SCHEME]
    fams = summarise_families(primary)
    others = [sc for sc in SCHEMES if sc != PRIMARY_SCHEME]
    return {
        "data": [str(f) for _, f in specs],
        "code": code,
        "setup": {
            "real_world": {
                "reference": "top (64 rings), T_world_sensor = identity",
                "targets": "left, right: fixed, T_world_sensor = refined extrinsic",
                "time": Scene.time,
            },
            "hesai": {
                "reference": "p64 (Hesai Pandar64), T_world_sensor = identity",
                "targets": "qt_201..qt_204 (Hesai PandarQT): fixed, T_world_sensor = refined extrinsic",
                "time": f"none in the files (per-point timestamp all zeros): every frame stamp = "
                        f"{NO_TIME_STAMP_NS} ns, no per-point t",
            },
            "datasets": "1 frame each (reference + target); one attack per attacked copy",
            "extrinsics": "ground planes (roll, pitch, z) -> yaw scan (1 deg, full circle) -> G-ICP "
                          f"{[m for m, _ in GICP_STAGES]} m; target points >= {MIN_RANGE_M} m",
            "tests": list(SINGLE_FRAME_TESTS),
            "alpha": cfg.integrity.alpha,
            "calibration": {
                "pooled": "leave-one-scene-out over all 4 scenes: each scene's nulls from the clean frames of "
                          "the other 3 (real_world scene: 4 real_world + 4 hesai frames; hesai: 6 real_world)",
                "per_family": "real_world: leave-one-scene-out within real_world (4 frames); hesai: "
                              "leave-one-target-out within the hesai scene (the other 3 QT frames)",
                "primary": PRIMARY_SCHEME,
            },
            "tree": {k: v for k, v in TREE.items()},
            "fake_object": {**PEDESTRIAN, "object": "pedestrian"},
            "positions": "per target and distance band: the farthest distance with a reference see-through score"
                         " >= min_visibility (best score there), >= 60 deg apart in bearing; the injection must "
                         "give min_injected points and a ground within 0.5 m of the reference's",
        },
        **{fam: summ for fam, summ in fams.items()},
        "calibration_schemes": compare_schemes(results),
        "n_cases": {fam: {k: sum(r["kind"] == k and r["family"] == fam for r in primary)
                          for k in ("none", "tree", "fake_object")} for fam in fams},
        "positions_rejected": rejected_summary(rejected),
        "extrinsics": {k: e.summary() for k, e in extr.items()},
        "extrinsic_spread_across_scenes": extrinsic_spread(extr, TARGETS),
        "extrinsic_checks": checks,
        "calibration": {sc: {k: json.loads(json.dumps(c, default=float)) for k, c in cals[sc].items()}
                        for sc in SCHEMES},
        "cases": {r["case"]: case_line(r) for r in primary},
        **{f"cases_{sc}": {r["case"]: short_line(r) for r in results[sc]} for sc in others},
        "config": {"results": results, "positions_rejected": rejected},
    }
