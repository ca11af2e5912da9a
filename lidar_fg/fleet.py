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
from pathlib import Path

from lidar_fg.errors import InputError
from lidar_fg.io.dataset import Dataset
from lidar_fg.io.outputs import write_summary
from lidar_fg.io.paths import check_name, check_output, mark_output
from lidar_fg.pipeline.run import ReferenceModel, build_reference_models
from lidar_fg.progress import progress as progress_bar
from lidar_fg.sync import SyncConfig, SyncRun, synchronise, write_outputs

log = logging.getLogger(__name__)


def _sync_target(ds: Dataset, name: str, mode: str, method: str, cfg: SyncConfig, ref: ReferenceModel,
                 keep_details: bool, progress: bool = False) -> SyncRun:
    """One target's run (a Dask task, or a step of the serial loop). Without ``keep_details`` the run drops
    what only in-process callers read (the shared reference model, stage d's per-frame G-ICP data)."""
    t0 = time.perf_counter()
    run = synchronise(ds, mode=mode, method=method, cfg=cfg, progress=progress, target=name, reference_model=ref)
    run.info["sync_s"] = time.perf_counter() - t0  # this target's stream, wall clock (the shared model not included)
    if not keep_details:
        run = dataclasses.replace(run, reference=None, sequence=None, target_init=None)
    return run


def synchronise_targets(ds: Dataset, mode: str = "offline", method: str = "fg", cfg: SyncConfig | None = None,
                        targets: list[str] | None = None, workers: int | None = None, scheduler: str | None = None,
                        progress: bool = False) -> dict[str, SyncRun]:
    """:func:`~lidar_fg.sync.synchronise` for every target of ``ds`` (``targets``: only these), in dataset order.

    ``workers`` N starts a local Dask cluster of N single-threaded worker processes for the run; ``scheduler``
    (an address) uses an existing cluster instead. Neither: serially in this process. The runs of Dask tasks
    carry no ``reference`` / ``sequence`` / ``target_init`` (they stay on the workers)."""
    cfg = cfg or SyncConfig()
    names = [r.name for r in ds.targets] if targets is None else list(targets)
    if not names:
        raise InputError("dataset has no target scanner", ds.root / "dataset.json")
    for n in names:
        ds.select(n)  # an unknown name fails here, before the reference model is built
    if workers is not None and scheduler is not None:
        raise InputError("give --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    ref = build_reference_models(ds.references, cfg.pipeline, progress=progress)
    t_ref = time.perf_counter() - t0
    log.info("reference model: %d frames, %d map points, built in %.1f s; %d targets", len(ref.frames),
             len(ref.map_points), t_ref, len(names))
    if workers is None and scheduler is None:
        runs = {}
        for i, n in enumerate(names):
            if progress and len(names) > 1:
                log.info("target %d of %d: %s", i + 1, len(names), n)
            runs[n] = _sync_target(ds, n, mode, method, cfg, ref, keep_details=True, progress=progress)
    else:
        runs = _on_dask(ds, names, mode, method, cfg, ref, workers, scheduler, progress)
    for run in runs.values():
        run.info["reference_model_s"] = t_ref  # built once, shared by all targets
        run.timings.add("stages_a_c.reference", t_ref)
    return runs


def _on_dask(ds, names, mode, method, cfg, ref, workers, scheduler, progress) -> dict[str, SyncRun]:
    """One task per target on a Dask cluster (a LocalCluster of ``workers`` processes, or ``scheduler``)."""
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
            log.info("dask: %d workers at %s; %d target streams", n_workers, client.scheduler.address, len(names))
            ref_f = client.scatter(ref, broadcast=True)  # the reference model crosses the network once per worker
            futures = {client.submit(_sync_target, ds, n, mode, method, cfg, ref_f, False, key=f"sync-{n}",
                                     pure=False): n for n in names}
            runs: dict[str, SyncRun] = {}
            for fut in progress_bar(as_completed(futures), len(futures), "sync (targets, dask)", progress):
                runs[futures[fut]] = fut.result()  # a task's error is raised here, naming its target's files
    finally:
        if cluster is not None:
            cluster.close()
    return {n: runs[n] for n in names}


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
