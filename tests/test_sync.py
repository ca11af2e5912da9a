"""End-to-end synchronisation (lidar_fg.sync) on short simulated rooftop runs, checked against truth.

One 22-frame rooftop dataset (seed 1) serves every test: the CLI round trip gives the offline fg run, the API
gives the paper baseline, and a copy with a stretch of reference frames deleted gives the online outage run.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from lidar_fg.cli import main
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.outputs import SYNC_COLUMNS, read_sync_csv
from lidar_fg.sim import simulate
from lidar_fg.sync import SyncConfig, synchronise, write_outputs

FRAMES = 22
DESIGN_COLUMNS = ("frame", "stamp", "t_est", "offset", "offset_sigma", "ref_frame", "similarity",
                  "x", "y", "z", "qx", "qy", "qz", "qw", "status")
OUTAGE = (8, 17)  # target frames without reference frames and GNSS (online outage test)


@pytest.fixture(scope="module")
def rooftop(tmp_path_factory) -> Path:
    return Path(simulate("rooftop", out=tmp_path_factory.mktemp("sync") / "rooftop", frames=FRAMES, seed=1,
                         progress=False))


@pytest.fixture(scope="module")
def cli_offline(rooftop, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sync") / "fg_offline"
    assert main(["sync", str(rooftop), "--out", str(out), "--mode", "offline", "--method", "fg", "--quiet"]) == 0
    assert main(["eval", str(rooftop), str(out)]) == 0
    return out


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@pytest.fixture(scope="module")
def paper_run(rooftop, tmp_path_factory):
    """The paper's method on the dataset, with the INFO log of the run (one run serves both tests)."""
    out = tmp_path_factory.mktemp("sync") / "paper"
    log, handler = logging.getLogger("lidar_fg"), _Records()
    level = log.level
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        run = synchronise(load_dataset(rooftop), "offline", "paper")
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
    write_outputs(out, run)
    return out, run, "\n".join(handler.messages)


@pytest.fixture(scope="module")
def paper(paper_run) -> Path:
    return paper_run[0]


@pytest.fixture(scope="module")
def outage(rooftop, tmp_path_factory) -> tuple[Path, Path]:
    """A copy of the dataset with no clock evidence around target frames OUTAGE (reference frames and GNSS fixes
    deleted; GNSS alone already keeps the offset sigma flat), synchronised online."""
    ds_path = tmp_path_factory.mktemp("sync") / "outage"
    shutil.copytree(rooftop, ds_path)
    tf = load_dataset(ds_path).truth().frames
    # 0.4 s margins: the predicted search window (4 predicted sigmas) must not reach past the gap
    t0, t1 = tf["t_true"][OUTAGE[0]] - 0.4, tf["t_true"][OUTAGE[1] - 1] + 0.4
    removed = 0
    for f in sorted((ds_path / "reference" / "frames").iterdir()):
        if t0 <= int(f.stem) * 1e-9 <= t1:
            f.unlink()
            removed += 1
    assert removed >= OUTAGE[1] - OUTAGE[0]
    gnss = ds_path / "target" / "gnss.csv"
    lines = gnss.read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if not t0 <= float(ln.split(",")[0]) <= t1]
    assert len(keep) < len(lines) - (OUTAGE[1] - OUTAGE[0])
    gnss.write_text("\n".join(keep) + "\n")
    # A poor clock (random walk 0.05 s/sqrt(s) instead of 1e-4) makes the growth visible within a second. With the
    # default clock the offset sigma grows by ~1e-7 s per frame, less than what the outage frames' map registrations
    # still tell about the clock through the pose chain and the GNSS factors before the gap (measured: the sigma
    # fell 0.2-0.6 ms per frame, 46.6 -> 43.9 ms over 9 outage frames, even at 0.01 s/sqrt(s)).
    rw = 0.05
    cfg = SyncConfig()
    cfg = cfg.replace(online=cfg.online.replace(factors=cfg.online.factors.replace(clock_bias_rw=rw),
                                                clock=cfg.online.clock.replace(clock_bias_rw=rw)))
    out = ds_path.parent / "online"
    write_outputs(out, synchronise(load_dataset(ds_path), "online", "fg", cfg))
    return ds_path, out


def _offset_error_ms(ds: Path, out: Path) -> np.ndarray:
    rows = read_sync_csv(out / "sync.csv")
    return (rows["offset"] - load_dataset(ds).truth().frames["offset_true"]) * 1e3


def _check_rows(out: Path) -> dict:
    header = (out / "sync.csv").read_text().splitlines()[0].split(",")
    # the design's columns in its order, then ``reason`` (issue 14: why a row is not ok)
    assert tuple(header) == (*DESIGN_COLUMNS, "reason") == SYNC_COLUMNS
    rows = read_sync_csv(out / "sync.csv")
    assert np.array_equal(rows["frame"], np.arange(FRAMES))  # exactly one row per target frame, in order
    assert set(rows["status"]) <= {"ok", "unverifiable", "rejected"}
    assert np.all(np.diff(rows["stamp"]) > 0)
    return rows


def test_one_row_per_target_frame_every_mode(cli_offline, paper, outage):
    for out in (cli_offline, paper, outage[1]):
        rows = _check_rows(out)
        ok = rows["status"] == "ok"
        assert np.isfinite(rows["offset"][ok]).all() and np.isfinite(rows["x"][ok]).all()


def test_cli_round_trip_writes_outputs(rooftop, cli_offline):
    for name in ("sync.csv", "trajectory.tum", "summary.json", "eval.json"):
        assert (cli_offline / name).is_file(), name
    tum = np.loadtxt(cli_offline / "trajectory.tum")
    assert tum.shape[1] == 8 and 0 < len(tum) <= FRAMES
    summary = json.loads((cli_offline / "summary.json").read_text())
    assert summary["target_frames"] == FRAMES and summary["mode"] == "offline"
    ev = json.loads((cli_offline / "eval.json").read_text())
    assert ev["frames"] == FRAMES
    # measured (22 frames, seed 1, defaults): offset RMSE 23.9 ms over all frames, every frame within 0.5 sigma (4.9 ms
    # before the registrations shared a bias M(j): the map's clock evidence averaged over frames as if independent,
    # docs/estimation.md); position RMSE 3.8 cm. The clock is not lost (half a 10 Hz period) and the sigmas cover it
    assert ev["offset_ms_all_frames"]["rmse"] < 50.0
    rows = read_sync_csv(cli_offline / "sync.csv")
    z = (rows["offset"] - load_dataset(rooftop).truth().frames["offset_true"]) / rows["offset_sigma"]
    assert np.all(np.abs(z) < 3.0), z
    assert ev["translation_m"]["rmse"] < 0.08


def test_fg_offline_beats_paper_on_offset(rooftop, cli_offline, paper):
    # measured (22 frames, seed 1): fg offline offset RMSE 23.9 ms over all frames (4.9 ms before M(j), above), paper
    # 315 ms (its smallest-G-ICP-residual frame is wrong in most frames, off by 100-600 ms): 13x. Thresholds: the clock
    # not lost (half a 10 Hz period) and paper worse by more than 5x
    e_fg = _offset_error_ms(rooftop, cli_offline)
    e_paper = _offset_error_ms(rooftop, paper)
    rmse_fg = np.sqrt(np.nanmean(e_fg**2))
    rmse_paper = np.sqrt(np.nanmean(e_paper**2))
    assert np.isfinite(e_fg).all()
    assert rmse_fg < 50.0
    assert rmse_paper > 5 * rmse_fg


def test_online_outage_is_unverifiable_with_growing_sigma(outage):
    _, out = outage
    rows = _check_rows(out)
    status, sigma = rows["status"], rows["offset_sigma"]
    assert np.isfinite(rows["offset"]).all() and np.isfinite(sigma).all()  # no skipped frame, always an estimate
    inside = np.arange(OUTAGE[0] + 3, OUTAGE[1])  # 3 frames of margin: rig sightings and matches just before the gap
    # no frame claims a clock in the gap: unverifiable, or rejected where a match against the sweeps after the gap
    # (inside the predicted window near its end) contradicted the clock
    assert np.all(np.isin(status[inside], ["unverifiable", "rejected"])), status[inside]
    # only the clock model carries the offset through the outage: its sigma grows frame by frame
    # (measured: 18.6 ms at frame 3 -> 67.7 ms at frame 20, no reference evidence from frame 3 to 20)
    assert np.all(np.diff(sigma[inside]) > 0), sigma[inside]
    assert np.any(status[: OUTAGE[0]] == "ok")  # tied to the reference before the outage


def test_info_log_says_what_each_stage_found(paper_run):
    """-v (INFO) tells what each stage found: the reference model, the initial poses, stage d and the sync."""
    _, run, text = paper_run
    assert f"reference 'reference': {len(run.reference.frames)} sweeps; base map {len(run.reference.basemap)}" in text
    assert f"target 'target': {FRAMES} frames; initial poses from GNSS and AHRS" in text
    m = re.search(rf"stage d: (\d+) of {FRAMES} frames registered against the base map", text)
    assert m and int(m.group(1)) >= FRAMES - 2  # measured: 22 of 22
    counts = {s: [r.status for r in run.rows].count(s) for s in dict.fromkeys(r.status for r in run.rows)}
    assert f"sync (offline, paper): {FRAMES} frames {counts}" in text
