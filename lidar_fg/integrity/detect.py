"""``lidar-fg detect``: synchronise, gather each frame's evidence, calibrate the nulls on the data, test,
and decide one verdict per target frame.

    run = detect(load_dataset("ds"))          # DetectConfig defaults: offline fg sync, alpha = 0.01
    write_detect_outputs("out", run)          # integrity.csv, tests.csv, suspects.json, sync.csv, ...

The core loop (:func:`detect`): sync -> per frame spatial evidence (free space, missing returns, residuals)
-> time evidence (Kalman track, likelihood ratios) -> calibrate -> tests -> verdicts.

Verdict of a frame: the tests that ran on it (``m`` of them) are each run at ``alpha / m`` (Bonferroni),
so the verdict's family-wise false-alarm rate is at most ``alpha``; the local tests inside
``free_space`` / ``missing_return`` are combined by Benjamini-Hochberg at that level. ``spoofed`` when any
test rejects; ``clean`` when none does and at least one test with evidence about the content or its time
ran; ``unverifiable`` otherwise (no pose or time, nothing the reference can check; a target whose pose rests on an
unverified global registration gets only the duplicate test, ``TargetInit.pose_problem``).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from lidar_fg.errors import ConfigError, InputError
from lidar_fg.geometry import transform_points
from lidar_fg.integrity.calibration import Calibration, fitted_on, save_calibration
from lidar_fg.integrity.config import TESTS, DetectConfig, IntegrityConfig
from lidar_fg.integrity.spatial import (
    FrameEvidence,
    ReferenceViews,
    covering_evidence,
    reference_judges,
    registration_residuals,
)
from lidar_fg.integrity.stats import (
    BetaBinomialNull,
    ChiSquareNull,
    GapNull,
    NegBinomialNull,
    TestResult,
    bh_adjusted,
)
from lidar_fg.integrity.temporal import (
    TimeEvidence,
    calibrate_time,
    duplicate_tests,
    frame_digest,
    pose_time_residuals,
    time_evidence,
    time_tests,
)
from lidar_fg.io.dataset import Dataset
from lidar_fg.io.outputs import TEST_COLUMNS, IntegrityRow, write_integrity_csv, write_summary, write_suspects
from lidar_fg.io.paths import check_output, mark_output
from lidar_fg.io.tables import save_npz, write_table
from lidar_fg.progress import progress as progress_bar
from lidar_fg.sync import SyncRun, navigation, synchronise, write_outputs
from lidar_fg.timing import Timings

log = logging.getLogger(__name__)

CONTENT_TESTS = ("global_chi2", "free_space", "missing_return", "time_nis", "time_cusum")


@dataclass
class IntegrityRun:
    """Everything ``detect`` produced: one row and one list of test results per target frame."""

    sync: SyncRun
    cfg: DetectConfig
    rows: list[IntegrityRow]
    tests: list[list[TestResult]]
    suspects: list[dict]
    calibration: Calibration
    evidence: list[FrameEvidence] = field(repr=False)
    time: TimeEvidence | None = field(default=None, repr=False)
    timings: Timings = field(default_factory=Timings)

    def summary(self) -> dict:
        verdicts = [r.verdict for r in self.rows]
        flagged = {n: sum(any(t.test == n and t.rejected for t in ts) for ts in self.tests) for n in TESTS}
        return {
            "dataset": str(self.sync.dataset.root),
            "alpha": self.cfg.integrity.alpha,
            "tests": list(self.cfg.integrity.tests),
            "counts": {v: verdicts.count(v) for v in ("clean", "spoofed", "unverifiable")},
            "frames_flagged_by_test": flagged,
            "frames_judged_by_reference": dict(Counter(e.reference for e in self.evidence if e.ok)),
            "calibration": self.calibration.to_dict(),
            "timings_ms": self.timings.summary(),
            "n_suspects": len(self.suspects),
        }


# ------------------------------------------------------------------------------------------------ evidence
def gather_evidence(run: SyncRun, cfg: IntegrityConfig, progress: bool = False) -> list[FrameEvidence]:
    """Spatial evidence of every target frame at its estimated pose and time (one entry per frame)."""
    if run.reference is None or run.sequence is None:
        raise ConfigError("integrity tests need a factor-graph sync run (method 'fg'): it keeps stage d's output")
    seq = run.sequence
    problem = _pose_problem(run)
    if problem:  # the frames stand at a guessed place: nothing there is evidence for or against them
        return [FrameEvidence(est.frame, problem=problem) for est in run.estimates]
    judges = reference_judges([ReferenceViews(m, cfg) for m in run.reference.all_references], run.target_init)
    out = []
    for est, pose in progress_bar(zip(run.estimates, seq.poses, strict=True), len(seq.poses), "integrity", progress):
        try:
            T = est.T_map_sensor
            pts = transform_points(T, pose.points_sensor)
            rp, rm2 = registration_residuals(pose)
            ev = covering_evidence(est.frame, pts, T[:3, 3], est.t_est, judges, cfg, rp, rm2)
        except (ValueError, np.linalg.LinAlgError, MemoryError) as e:  # a frame never stops the stream
            log.warning("frame %d: integrity evidence failed: %s", est.frame, e)
            ev = FrameEvidence(est.frame, problem=f"evidence failed: {e}")
        out.append(ev)
    return out


def calibrate(evidence: list[FrameEvidence], time: TimeEvidence | None, cfg: IntegrityConfig) -> Calibration:
    """Fit every null on the data, robustly (attacked frames / clusters are a minority and get trimmed)."""
    raw = np.concatenate([e.residual_m2[np.isfinite(e.residual_m2)] for e in evidence if e.ok] or [np.zeros(0)])
    scale = float(np.median(raw) / chi2.median(3)) if len(raw) else 1.0
    m, n = _residual_means(evidence, scale, cfg)
    try:
        gnull = ChiSquareNull.fit(m, n, cfg.trim_p)
    except ValueError:
        gnull = None
    # free space: the null of a frame's largest contradicting cluster (0 without one), fitted over frames,
    # so that many contradicting clusters in a minority of attacked frames cannot dominate the fit
    fk = np.array([max((c.k for c in e.clusters), default=0) for e in evidence if e.ok])
    objs = [c for e in evidence for c in e.objects]
    mk, mn = np.array([c.k for c in objs]), np.array([c.n for c in objs])
    gk, gn, gp = _gap_arrays(objs)
    tcal = calibrate_time(time, cfg) if time is not None else None
    return Calibration(
        scale,
        gnull,
        NegBinomialNull.fit(fk, cfg.trim_p),
        BetaBinomialNull.fit(mk, mn, cfg.trim_p),
        tcal,
        GapNull.fit(gk, gn, gp, cfg.trim_p),
    )


def _gap_arrays(objects) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gap_k, gap_n, gap_p0) of reference objects, as arrays."""
    return tuple(np.array([getattr(c, a) for c in objects]) for a in ("gap_k", "gap_n", "gap_p0"))


def _residual_means(evidence: list[FrameEvidence], scale: float, cfg: IntegrityConfig):
    m = np.full(len(evidence), np.nan)
    n = np.zeros(len(evidence))
    for i, e in enumerate(evidence):
        if e.ok and len(e.residual_m2):
            u = np.minimum(np.nan_to_num(e.residual_m2 / scale, nan=cfg.residual_cap), cfg.residual_cap)
            m[i], n[i] = float(u.mean()), len(u)
    return m, n


# ------------------------------------------------------------------------------------------------ tests
def _local(name: str, clusters, null, alpha: float, gap: GapNull | None = None):
    """The local tests of one frame combined by BH: the family p-value is the smallest adjusted p.
    Free space tests each cluster's contradicting count ``k``; missing return ``k`` of ``n`` rays through,
    and with ``gap`` the object's scan gap, the two per object combined by Bonferroni (2 x the smaller p).
    The statistic is the best cluster's ``k`` (dof ``n``); when its scan gap gave the smaller p, the rays
    missing from its footprint (expected - observed, dof ``gap_n``). Returns (result, BH-adjusted p per
    cluster, the statistic's threshold as a function of the per-cluster level)."""
    if not clusters:
        return TestResult(name, alpha=alpha), np.zeros(0), None
    k = np.array([c.k for c in clusters])
    n = np.array([c.n for c in clusters])
    p = null.p_value(k) if isinstance(null, NegBinomialNull) else null.p_value(k, n)
    p_own = p.copy()
    if gap is not None:
        pg = gap.p_value(*_gap_arrays(clusters))
        p = np.minimum(1.0, 2.0 * np.minimum(p, pg))
    adj = bh_adjusted(p)
    i = int(np.argmin(adj))
    c = clusters[i]
    expected = gap.expected(c.gap_n, c.gap_p0) if gap is not None and c.gap_n > 0 else 0.0
    if gap is not None and pg[i] < p_own[i] and expected > c.gap_k:
        res = TestResult(name, float(expected - c.gap_k), float(c.gap_n), float(adj[i]), alpha)
        return res, adj, lambda a: expected - gap.threshold(c.gap_n, c.gap_p0, a / 2)
    res = TestResult(name, float(k[i]), float(n[i]), float(adj[i]), alpha)
    if isinstance(null, NegBinomialNull):
        return res, adj, null.threshold
    return res, adj, lambda a: null.threshold(int(n[i]), a / (2 if gap is not None else 1))


def decide(evidence, time, digests, cal: Calibration, cfg: IntegrityConfig, origin_world: np.ndarray):
    """Per frame: run the tests, set each at alpha/m, decide the verdict; and the suspects list."""
    K = len(evidence)
    m, n = _residual_means(evidence, cal.residual_scale, cfg)
    nis, cus = time_tests(time, cal.time, cfg) if (time is not None and cal.time is not None) else ([None] * K,) * 2
    dup = duplicate_tests(digests, cfg.alpha) if digests is not None else [None] * K
    rows, all_tests, suspects = [], [], []
    for k, ev in enumerate(evidence):
        tests: dict[str, TestResult] = {}
        local_adj: dict[str, np.ndarray] = {}
        local_thr: dict = {}
        if "global_chi2" in cfg.tests:
            tests["global_chi2"] = (
                cal.global_null.test("global_chi2", m[k], int(n[k]), cfg.alpha)
                if cal.global_null is not None
                else TestResult("global_chi2", alpha=cfg.alpha)
            )
        for name, clusters, null in (
            ("free_space", ev.clusters, cal.free_null),
            ("missing_return", ev.objects, cal.missing_null),
        ):
            if name in cfg.tests:
                gap = cal.gap_null if name == "missing_return" else None
                tests[name], local_adj[name], local_thr[name] = _local(name, clusters, null, cfg.alpha, gap)
        for name, res in (("time_nis", nis[k]), ("time_cusum", cus[k]), ("duplicate", dup[k])):
            if name in cfg.tests:
                tests[name] = res if res is not None else TestResult(name, alpha=cfg.alpha)
        ran = [t for t in tests.values() if t.ran]
        a = cfg.alpha / max(len(ran), 1)
        for t in ran:
            _set_level(t, a, cal)
            if local_thr.get(t.test) is not None:  # the best cluster's threshold at rank 1 of BH (Bonferroni)
                n_local = len(ev.clusters if t.test == "free_space" else ev.objects)
                t.threshold = float(local_thr[t.test](a / max(n_local, 1)))
        n_suspect = 0
        for name, clusters in (("free_space", ev.clusters), ("missing_return", ev.objects)):
            adj = local_adj.get(name)
            if adj is None or not len(adj):
                continue
            for c, p in zip(clusters, adj, strict=True):
                if p <= a:
                    n_suspect += c.n_points
                    suspects.append(_suspect(k, name, float(p), c, origin_world))
        if tests.get("global_chi2") is not None and tests["global_chi2"].rejected and n_suspect == 0:
            n_suspect = int(np.sum(~np.isfinite(ev.residual_m2)))
        rows.append(_verdict(k, ran, n_suspect, len(ran)))
        all_tests.append(list(tests.values()))
    return rows, all_tests, suspects


def _set_level(t: TestResult, a: float, cal: Calibration) -> None:
    t.alpha = a
    t.rejected = bool(t.p_value <= a)
    if t.test in ("global_chi2", "time_nis") and np.isfinite(t.dof):
        t.threshold = float(chi2.isf(a, t.dof))
    elif t.test == "time_cusum" and cal.time is not None:
        t.threshold = cal.time.cusum_threshold(a)


def _verdict(k: int, ran: list[TestResult], n_suspect: int, m: int) -> IntegrityRow:
    if not ran:
        return IntegrityRow(k, "unverifiable")
    best = min(ran, key=lambda t: t.p_value)
    p = min(1.0, best.p_value * m)
    if any(t.rejected for t in ran):
        verdict = "spoofed"
    elif any(t.test in CONTENT_TESTS for t in ran):
        verdict = "clean"
    else:
        verdict = "unverifiable"
    return IntegrityRow(k, verdict, p, best.statistic, best.dof, best.test, int(n_suspect))


def _suspect(k: int, test: str, p: float, c, origin_world: np.ndarray) -> dict:
    gap = {"gap_k": int(c.gap_k), "gap_n": int(c.gap_n)} if test == "missing_return" else {}
    return {
        "frame": k,
        "test": test,
        "p_value": p,
        "centroid": (c.centroid + origin_world).tolist(),
        "bbox_min": (c.bbox_min + origin_world).tolist(),
        "bbox_max": (c.bbox_max + origin_world).tolist(),
        "n_points": int(c.n_points),
        "k": int(c.k),
        "n": int(c.n),
    } | gap


# ------------------------------------------------------------------------------------------------ driver
def _seed(run: SyncRun) -> tuple[float, float, float] | None:
    """The smoother's clock at the first frame that has one: (offset, sigma, drift over the first second)."""
    ok = [e for e in run.estimates if np.isfinite(e.offset) and np.isfinite(e.offset_sigma)]
    if len(ok) < 2:
        return None
    a = ok[0]
    b = next((e for e in ok if e.stamp - a.stamp >= 1.0), ok[-1])
    drift = (b.offset - a.offset) / (b.stamp - a.stamp) if b.stamp > a.stamp else 0.0
    return float(a.offset), float(max(a.offset_sigma, 1e-3)), float(np.clip(drift, -1e-4, 1e-4))


def detect(
    ds: Dataset,
    cfg: DetectConfig | None = None,
    progress: bool = False,
    sync_run: SyncRun | None = None,
    calibration: Calibration | None = None,
) -> IntegrityRun:
    """Integrity tests on every target frame of ``ds`` (one verdict per frame).

    ``sync_run``: reuse a factor-graph sync run of the same dataset; ``calibration``: nulls fitted elsewhere
    (e.g. on a clean recording of the same rig) instead of on this sequence.
    """
    cfg = cfg or DetectConfig()
    icfg = cfg.integrity
    unknown = sorted(set(icfg.tests) - set(TESTS))
    if unknown:
        raise ConfigError(f"IntegrityConfig.tests: unknown test(s) {unknown}; known: {list(TESTS)}")
    if not 0 < icfg.alpha < 1:
        raise ConfigError(f"IntegrityConfig.alpha must be in (0, 1), got {icfg.alpha}")
    timings = Timings()
    if sync_run is None:
        with timings.timer("sync"):
            sync_run = synchronise(ds, mode=cfg.mode, method="fg", cfg=cfg.sync, progress=progress)
    with timings.timer("evidence.spatial"):
        evidence = gather_evidence(sync_run, icfg, progress)
    with timings.timer("evidence.time"):
        liks = sync_run.sequence.likelihoods[cfg.sync.variant]
        time = time_evidence(ds.target.stamps, liks, _seed(sync_run), icfg, cfg.sync.online.clock)
        if icfg.pose_time:
            nav = navigation(ds, sync_run.reference.T_map_world)
            time.pose_time = pose_time_residuals(sync_run.sequence.poses, sync_run.estimates, nav)
    with timings.timer("evidence.digests"):
        digests = ([frame_digest(f.points, icfg.duplicate_min_points) for f in ds.target]
                   if "duplicate" in icfg.tests else None)
    with timings.timer("calibrate"):
        if calibration is None:
            cal = calibrate(evidence, time, icfg)
        elif calibration.incomplete:
            cal = calibration.completed(calibrate(evidence, time, icfg))
            if cal.self_fitted:
                log.warning("calibration %s lacks %s: fitted on this sequence instead", cal.source,
                            ", ".join(cal.self_fitted))
        else:
            cal = calibration
    unverified = _pose_problem(sync_run)
    if unverified:  # spatial and time tests would judge the target at a guessed place; the duplicate test does not
        log.warning("integrity: %s: only pose-free tests (duplicate) can judge its frames; the others are "
                    "unverifiable", unverified)
    with timings.timer("decide"):
        rows, tests, suspects = decide(evidence, None if unverified else time, digests, cal, icfg,
                                       sync_run.origin_world)
    if len(rows) != len(ds.target):
        raise RuntimeError(f"internal error: {len(rows)} integrity rows for {len(ds.target)} target frames")
    run = IntegrityRun(sync_run, cfg, rows, tests, suspects, cal, evidence, time, timings)
    s = run.summary()
    log.info("integrity: %d frames at family-wise alpha %g, tests %s, nulls %s: %s; frames flagged by test %s; %d "
             "suspect clusters", len(rows), icfg.alpha, ", ".join(icfg.tests),
             "self-calibrated" if cal.source == "self" else f"from {cal.source}", s["counts"],
             {k: v for k, v in s["frames_flagged_by_test"].items() if v} or "none", len(suspects))
    return run


def _pose_problem(run: SyncRun) -> str:
    """Why the target's pose is not verified (``TargetInit.pose_problem``), else ""."""
    return run.target_init.pose_problem if run.target_init is not None else ""


def write_detect_outputs(out: str | Path, run: IntegrityRun) -> dict[str, Path]:
    """The sync outputs plus ``integrity.csv``, ``tests.csv``, ``suspects.json``, ``reference_map.npz``,
    ``detect_config.json``, ``calibration.json`` (the nulls the run used: ``--calibration OUT`` judges another
    recording with them) and an ``integrity`` section in ``summary.json``."""
    out = check_output(out, "detect", sources=(run.sync.dataset.root,), must_be_empty=False)
    out.mkdir(parents=True, exist_ok=True)
    run_id = mark_output(out, "detect", files=(), complete=False)
    paths = write_outputs(out, run.sync, command=None)
    n = len(run.sync.dataset.target)
    paths["integrity"] = write_integrity_csv(out / "integrity.csv", run.rows, n_frames=n)
    rows = [t.to_row(k) for k, ts in enumerate(run.tests) for t in ts]
    paths["tests"] = write_table(out / "tests.csv", TEST_COLUMNS, [[r[c] for c in TEST_COLUMNS] for r in rows])
    paths["suspects"] = write_suspects(out / "suspects.json", run.suspects)
    ref = run.sync.reference
    if ref is not None:
        pts = np.vstack([m.basemap.points for m in ref.all_references])
        if len(pts) > 200_000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
        save_npz(out / "reference_map.npz", points=pts + run.sync.origin_world)
        paths["reference_map"] = out / "reference_map.npz"
    paths["detect_config"] = run.cfg.save(out / "detect_config.json")
    unverified = _pose_problem(run.sync)
    if unverified:  # its nulls were fitted on evidence taken at a guessed place: no calibration for another run
        log.warning("%s: no calibration.json written: %s", out, unverified)
    else:
        try:
            paths["calibration"] = save_calibration(out, run.calibration, fitted_on(run))
        except InputError as e:  # a null this run could not fit (NaN): its outputs stand, its calibration is not one
            log.warning("%s: no calibration.json written: %s", out, e)
    summary = {**run.sync.summary(), "integrity": run.summary()}
    paths["summary"] = write_summary(out / "summary.json", summary)
    mark_output(out, "detect", files=paths.values(), run_id=run_id)
    return paths


def fit_calibration(ds: Dataset, cfg: DetectConfig | None = None,
                    progress: bool = False) -> tuple[Calibration, dict, IntegrityRun]:
    """Run ``detect`` on the clean recording ``ds`` and return ``(calibration, fitted_on, run)``: the nulls it
    fitted on itself and the record of where and how (:func:`fitted_on`)."""
    run = detect(ds, cfg, progress=progress)
    unverified = _pose_problem(run.sync)
    if unverified:
        raise InputError(f"cannot fit the integrity nulls on this recording: {unverified}; its spatial and time "
                         "evidence was taken at a guessed pose (give the target an initial pose or navigation, or "
                         "calibrate on another clean recording)", path=ds.root)
    record = fitted_on(run)
    judged, flagged = record["frames_with_verdict"], record["flagged"]
    if judged and flagged > 3 * run.cfg.integrity.alpha * judged + 2:
        log.warning("calibration recording %s: its own nulls flag %d of %d frames at alpha %g; is it clean?",
                    ds.root, flagged, judged, run.cfg.integrity.alpha)
    return replace(run.calibration, source=f"fitted on {ds.root}"), record, run
