"""Every target of a dataset against its reference: one process, or one task per target stream on Dask.

    runs = synchronise_targets(load_dataset("city"))                 # serially, in this process
    runs = synchronise_targets(ds, workers=2)                        # a dask.distributed LocalCluster
    runs = synchronise_targets(ds, scheduler="tcp://10.0.0.5:8786")  # an existing cluster
    write_fleet_outputs("out", runs)   # out/<target>/sync.csv, ... and out/summary.json over all targets

Stages a-c on the reference (its base map, moving objects, tracks) are built once, here, and shared: on Dask
the model is scattered to every worker once and each task (one target stream) gets a reference to it. A task
runs the very code of the serial run on the same model, single-threaded, so the results are identical. Workers
read the frames from the dataset folder themselves: on a cluster of several machines the folder must lie at
the same path on each (a shared file system); only the model and each target's rows cross the network.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.io.dataset import Dataset
from lidar_fg.io.outputs import write_summary
from lidar_fg.io.paths import LOCK, MARKER, check_name, check_output, mark_output
from lidar_fg.pipeline.run import ReferenceModel, build_reference_models
from lidar_fg.progress import progress as progress_bar
from lidar_fg.sync import SyncConfig, SyncRun, check_inputs, matches_by_reference, synchronise, write_outputs
from lidar_fg.timing import Timings

if TYPE_CHECKING:
    from lidar_fg.integrity import DetectConfig, IntegrityRun
    from lidar_fg.integrity.calibration import Calibration

log = logging.getLogger(__name__)


#: names a target may not have: the files and folders a fleet run writes at the top of OUT
RESERVED_NAMES = frozenset({"summary.json", "eval.json", "config.json", "report.html", "figures", MARKER, LOCK})


def target_names(ds: Dataset, targets: list[str] | None = None) -> list[str]:
    """The targets a run covers: ``targets`` in the order given, each once, or every target of ``ds``."""
    return [r.name for r in ds.targets] if targets is None else list(dict.fromkeys(targets))


def check_targets(ds: Dataset, names: list[str]) -> None:
    """Before any heavy work: every name a target of ``ds`` with usable inputs (:func:`check_inputs`), and, when
    the run writes several target folders, none named like a file it writes at the top of OUT."""
    if not names:
        raise InputError("dataset has no target scanner", ds.root / "dataset.json")
    for n in names:
        view = ds.select(n)  # an unknown name: InputError listing the targets
        if len(names) > 1 and n in RESERVED_NAMES:
            raise InputError(f"target '{n}' is the name of a file a run with several targets writes at the top of "
                             "OUT; rename its scanner folder", ds.root / "dataset.json")
        check_inputs(view)


def _sync_target(ds: Dataset, name: str, mode: str, method: str, cfg: SyncConfig, ref: ReferenceModel,
                 keep_details: bool, progress: bool = False) -> SyncRun:
    """One target's run (a Dask task, or a step of the serial loop). Without ``keep_details`` the run drops
    what only in-process callers read (the shared reference model, stage d's per-frame G-ICP data)."""
    t0 = time.perf_counter()
    run = synchronise(ds, mode=mode, method=method, cfg=cfg, progress=progress, target=name, reference_model=ref,
                      inputs_checked=True)  # check_targets said its warnings before the run
    run.info["sync_s"] = time.perf_counter() - t0  # this target's stream, wall clock (the shared model not included)
    if not keep_details:
        run = dataclasses.replace(run, reference=None, sequence=None, target_init=None)
    return run


def _sync_chunk(ds: Dataset, name: str, start: int, stop: int, mode: str, method: str, cfg: SyncConfig,
                ref: ReferenceModel) -> SyncRun:
    """One time chunk (frames ``start`` .. ``stop - 1``) of one target, as a recording of its own."""
    view = ds.select(name)
    view.recordings = {**view.recordings, name: view.target.subset(start, stop)}
    return _sync_target(view, name, mode, method, cfg, ref, keep_details=False)


def chunk_spans(n: int, frames: int, overlap: int) -> list[tuple[int, int]]:
    """``[start, stop)`` of chunks of ``frames`` frames overlapping by ``overlap`` covering ``0 .. n - 1`` (one
    chunk when ``frames`` is 0 or covers it all; the last chunk ends at ``n``)."""
    if frames <= 0 or n <= frames:
        return [(0, n)]
    step = frames - overlap
    starts = list(range(0, n - frames, step)) + [n - frames]
    return [(a, a + frames) for a in dict.fromkeys(starts)]


def stitch_chunks(ds: Dataset, name: str, chunks: list[tuple[int, int, SyncRun]]) -> SyncRun:
    """One run of a whole target from its overlapping chunks: each frame's row, estimate and covariance from the
    chunk in which it lies farthest from an end (the smoother's estimates are weakest at a chunk's ends)."""
    view = ds.select(name)
    n = len(view.target)
    best = np.full(n, -1)
    margin = np.full(n, -1)
    for c, (a, b, _) in enumerate(chunks):
        k = np.arange(a, b)
        m = np.minimum(k - a, b - 1 - k)
        better = m > margin[k]
        best[k[better]], margin[k[better]] = c, m[better]
    if np.any(best < 0):
        raise RuntimeError(f"internal error: chunks {[(a, b) for a, b, _ in chunks]} do not cover {n} frames")
    rows, estimates, cov, time_ref = [], [], [], []
    timings = Timings()
    for k in range(n):
        a, _, run = chunks[best[k]]
        i = k - a
        rows.append(dataclasses.replace(run.rows[i], frame=k))
        if run.estimates:
            estimates.append(dataclasses.replace(run.estimates[i], frame=k))
        cov.append(run.pose_covariance[i])
        time_ref.append(run.time_reference[i] if run.time_reference else "")
    by_ref = matches_by_reference(estimates, time_ref) if len(estimates) == n else {}
    for _, _, run in chunks:
        timings.merge(run.timings)
    first = chunks[0][2]
    runs = [r for *_, r in chunks]
    info = {"inputs": check_inputs(view, warn=False), "chunks": [[a, b] for a, b, _ in chunks],
            "sync_s": sum(r.info.get("sync_s", 0.0) for r in runs), "matches_by_reference": by_ref,
            "ntp_steps_detected": sum(r.info.get("ntp_steps_detected") or 0 for r in runs),
            "chunk_info": [{k: v for k, v in r.info.items() if k != "inputs"} for r in runs]}
    return SyncRun(view, first.mode, first.method, first.cfg, rows, first.origin_world, timings, np.stack(cov), info,
                   estimates if len(estimates) == n else [], time_reference=time_ref)


def synchronise_targets(ds: Dataset, mode: str = "offline", method: str = "fg", cfg: SyncConfig | None = None,
                        targets: list[str] | None = None, workers: int | None = None, scheduler: str | None = None,
                        progress: bool = False, chunk_frames: int = 0, chunk_overlap: int | None = None,
                        keep_details: bool = False,
                        reference_model: ReferenceModel | None = None) -> dict[str, SyncRun]:
    """:func:`~lidar_fg.sync.synchronise` for every target of ``ds`` (``targets``: only these), in dataset order.

    ``workers`` N starts a local Dask cluster of N single-threaded worker processes for the run; ``scheduler``
    (an address) uses an existing cluster instead. Neither: serially in this process. The runs of Dask tasks
    carry no ``reference`` / ``sequence`` / ``target_init`` (they stay on the workers).

    ``chunk_frames`` (offline only): a longer target recording is smoothed in chunks of that many frames
    overlapping by ``chunk_overlap`` (default a quarter of a chunk), one task each, stitched by
    :func:`stitch_chunks`. ``keep_details``: serial runs keep ``reference`` / ``sequence`` / ``target_init`` (stage
    d's per-frame data, for ``--mcap`` or the integrity tests; memory grows with every target kept); never for
    Dask tasks or chunks. ``reference_model``: stages a-c built before (:func:`build_reference_models`)."""
    cfg = cfg or SyncConfig()
    names = target_names(ds, targets)
    check_targets(ds, names)  # before the reference model is built
    if workers is not None and scheduler is not None:
        raise InputError("give --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    if chunk_overlap is None:
        chunk_overlap = chunk_frames // 4
    if chunk_frames:
        if mode != "offline":
            raise InputError("time chunks are for offline runs (an online run is one causal stream)")
        if chunk_frames < 2 * chunk_overlap + 1 or chunk_overlap < 0:
            raise InputError(f"chunk_frames ({chunk_frames}) must exceed twice the overlap ({chunk_overlap})")
    t0 = time.perf_counter()
    ref = reference_model or build_reference_models(ds.references, cfg.pipeline, progress=progress)
    t_ref = time.perf_counter() - t0 if reference_model is None else None  # None: built before, by the caller
    log.info("reference model: %d references, %d map points%s; %d targets", len(ref.all_references),
             len(ref.map_points), "" if t_ref is None else f", built in {t_ref:.1f} s", len(names))
    spans = {n: chunk_spans(len(ds.select(n).target), chunk_frames, chunk_overlap) for n in names}
    tasks = [(n, a, b) for n in names for a, b in spans[n]] if chunk_frames else [(n, None, None) for n in names]
    if workers is None and scheduler is None:
        done = {}
        for i, (n, a, b) in enumerate(tasks):
            if progress and len(tasks) > 1:
                log.info("task %d of %d: %s%s", i + 1, len(tasks), n, "" if a is None else f" frames {a}..{b - 1}")
            done[(n, a, b)] = (_sync_target(ds, n, mode, method, cfg, ref, keep_details, progress=progress)
                               if a is None else _sync_chunk(ds, n, a, b, mode, method, cfg, ref))
    else:
        done = _on_dask(ds, tasks, mode, method, cfg, ref, workers, scheduler, progress)
    runs = {}
    for n in names:
        if not chunk_frames:
            runs[n] = done[(n, None, None)]
        else:
            runs[n] = stitch_chunks(ds, n, [(a, b, done[(n, a, b)]) for a, b in spans[n]])
    for run in runs.values():
        run.info["reference_model_s"] = t_ref  # built once, shared by all targets
        if t_ref is not None:
            run.timings.add("stages_a_c.reference", t_ref)
    return runs


def _on_dask(ds: Dataset, tasks: list[tuple[str, int | None, int | None]], mode: str, method: str, cfg: SyncConfig,
             ref: ReferenceModel, workers: int | None, scheduler: str | None,
             progress: bool) -> dict[tuple, SyncRun]:
    """One task per target (or per target chunk) on a Dask cluster (a LocalCluster of ``workers`` processes, or
    ``scheduler``); results by task."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as e:  # a core dependency; an install without it is broken
        raise InputError(f"--workers / --scheduler need dask.distributed ({e})") from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    try:
        with Client(cluster if cluster is not None else scheduler) as client:
            n_workers = len(client.scheduler_info()["workers"])
            log.info("dask: %d workers at %s; %d tasks", n_workers, client.scheduler.address, len(tasks))
            ref_f = client.scatter(ref, broadcast=True)  # the reference model crosses the network once per worker
            futures = {}
            for n, a, b in tasks:  # random keys (pure=False): runs sharing a scheduler never share results
                view = ds.select(n)  # only this target's recording travels with its task
                fut = (client.submit(_sync_target, view, n, mode, method, cfg, ref_f, False, pure=False)
                       if a is None else
                       client.submit(_sync_chunk, view, n, a, b, mode, method, cfg, ref_f, pure=False))
                futures[fut] = (n, a, b)
            done: dict[tuple, SyncRun] = {}
            for fut in progress_bar(as_completed(futures), len(futures), "sync (dask tasks)", progress):
                done[futures[fut]] = fut.result()  # a task's error is raised here, naming its target's files
    finally:
        if cluster is not None:
            cluster.close()
    return done


def fleet_summary(runs: dict[str, SyncRun]) -> dict:
    """One summary over all targets: per target its frames, status counts and time; totals."""
    per = {}
    for n, run in runs.items():
        s = run.summary()
        per[n] = {"target_frames": s["target_frames"], "status_counts": s["status_counts"],
                  "sync_s": s.get("sync_s"),
                  "ntp_steps_detected": s.get("ntp_steps_detected")}
    first = next(iter(runs.values()))
    counts: dict[str, int] = {}
    for p in per.values():
        for k, v in p["status_counts"].items():
            counts[k] = counts.get(k, 0) + v
    return {"dataset": str(first.dataset.root), "mode": first.mode, "method": first.method,
            "targets": list(runs), "target_frames": sum(p["target_frames"] for p in per.values()),
            "status_counts": counts, "reference_model_s": first.info.get("reference_model_s"), "per_target": per}


def write_fleet_outputs(out: str | Path, runs: dict[str, SyncRun], command: str = "sync") -> dict[str, Path]:
    """``OUT/<target>/`` with one target's files (:func:`~lidar_fg.sync.write_outputs`) per target, and
    ``OUT/summary.json`` over all of them (:func:`fleet_summary`); a single run keeps the flat layout."""
    if len(runs) == 1:
        return write_outputs(out, next(iter(runs.values())), command)
    first = next(iter(runs.values()))
    out = check_output(out, command, sources=(first.dataset.root,), must_be_empty=False)
    out.mkdir(parents=True, exist_ok=True)
    run_id = mark_output(out, command, files=(), complete=False)
    paths: dict[str, Path] = {}
    for name, run in runs.items():
        check_name(name, "target name", first.dataset.root / "dataset.json")
        paths[name] = write_outputs(out / name, run, command)["sync"].parent
    paths["summary"] = write_summary(out / "summary.json", fleet_summary(runs))
    mark_output(out, command, files=paths.values(), run_id=run_id)
    return paths


def detect_targets(ds: Dataset, out: str | Path, cfg: DetectConfig, targets: list[str] | None = None,
                   calibration: Calibration | None = None, progress: bool = False,
                   after_write: Callable[[Path, IntegrityRun], object] | None = None,
                   sync_runs: dict[str, SyncRun] | None = None) -> dict[str, dict]:
    """Integrity tests on several targets, one at a time on one reference model: each target is synchronised,
    judged and written to ``OUT/<target>/`` (:func:`~lidar_fg.integrity.write_detect_outputs`; then
    ``after_write(folder, run)``) before the next starts, so memory holds one target's stage d; ``OUT/summary.json``
    over all. ``sync_runs``: factor-graph runs of these targets made before with ``keep_details`` (with the same
    ``cfg.sync`` and mode), judged instead of synchronising again. Returns each target's detect summary."""
    from lidar_fg.integrity import detect, write_detect_outputs

    names = target_names(ds, targets)
    given = sync_runs or {}
    if any(given[n].sequence is None for n in names if n in given):
        raise InputError("detect needs sync runs with their stage-d data: synchronise_targets(keep_details=True)")
    check_targets(ds, names)
    out = check_output(out, "detect", sources=(ds.root,), must_be_empty=False)
    out.mkdir(parents=True, exist_ok=True)
    ref = (next(iter(given.values())).reference if given else None) or build_reference_models(
        ds.references, cfg.sync.pipeline, progress=progress)
    run_id = mark_output(out, "detect", files=(), complete=False)
    summaries: dict[str, dict] = {}
    for n in names:
        view = ds.select(n)
        srun = given.get(n) or synchronise(view, mode=cfg.mode, method="fg", cfg=cfg.sync, progress=progress,
                                           reference_model=ref, inputs_checked=True)
        run = detect(view, cfg, progress=progress, sync_run=srun, calibration=calibration)
        write_detect_outputs(out / n, run)
        if after_write is not None:
            after_write(out / n, run)
        summaries[n] = {"target_frames": len(run.rows), **run.summary()}
    write_summary(out / "summary.json", {"dataset": str(ds.root), "targets": names, "per_target": summaries})
    mark_output(out, "detect", files=[out / "summary.json", *(out / n for n in names)], run_id=run_id)
    return summaries
