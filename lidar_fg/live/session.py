"""A live target stream against a dataset's reference: push one frame, get one estimate and one verdict.

    session = LiveSession("ds", calibration="calib")     # the reference recording, the target's scanner.json
    result = session.push(frame)                         # a lidar_fg.Frame, in stamp order
    result.row.offset, result.row.offset_sigma, result.row.status, result.verdict.verdict

The estimate is the online synchroniser's (:class:`lidar_fg.sync.OnlineStream`, the same code as ``sync --mode
online``: on the same frames the rows are identical, except for a fixed target without a pose, which the live
session locates by global registration of its first frame alone where the batch run uses its first
``PipelineConfig.global_reg_frames``). The verdict runs the spatial integrity tests of the frame
(``global_chi2``, ``free_space``, ``missing_return``) at its estimated pose and time with nulls from a calibration
folder (``lidar-fg calibrate``); the sequence tests (``time_nis``, ``time_cusum``, ``duplicate``) are not run live.
Without a calibration every verdict is ``unverifiable``: a single frame cannot fit a null.

What the session loads from the dataset folder: the reference recording (stages a-c are built once, before the
first frame: the base map and the reference's moving objects over the whole recording), the target's
``scanner.json`` and its ``gnss.csv`` / ``ahrs.csv`` if any. The target's ``frames/`` may be empty.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lidar_fg.errors import ConfigError, InputError
from lidar_fg.geometry import invert, transform_points
from lidar_fg.integrity import DetectConfig, load_calibration
from lidar_fg.integrity.calibration import Calibration
from lidar_fg.integrity.detect import decide
from lidar_fg.integrity.spatial import (
    FrameEvidence,
    ReferenceViews,
    covering_evidence,
    reference_judges,
    registration_residuals,
)
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.io.outputs import IntegrityRow, SyncRow, write_integrity_csv, write_sync_csv, write_trajectory_tum
from lidar_fg.io.paths import mark_output
from lidar_fg.pipeline.run import build_reference_models, initialise_target
from lidar_fg.sync import OnlineStream, SyncConfig, navigation
from lidar_fg.types import Frame, FrameStatus, Recording

log = logging.getLogger(__name__)


@dataclass
class LiveResult:
    """What :meth:`LiveSession.push` returns for one frame."""

    row: SyncRow  # the sync.csv row: offset, sigma, pose (world frame), status
    verdict: IntegrityRow  # the integrity.csv row: clean / spoofed / unverifiable
    seconds: float  # wall time of the push (sync and tests)
    pose_covariance: np.ndarray | None = None  # (6, 6) [rot, trans] marginal of the pose, in the sensor frame
    # (GTSAM's right perturbation, as FrameEstimate.pose_covariance)
    points_sensor: np.ndarray | None = None  # the frame's points as registered (preprocessed, deskewed), sensor frame


class LiveSession:
    """Synchronises and checks a target stream, one frame at a time (see the module docstring).

    ``dataset``: a dataset folder (or a loaded :class:`~lidar_fg.io.dataset.Dataset`) with the reference recording
    and the target's scanner; ``target`` names the target when there are several. ``calibration``: a ``lidar-fg
    calibrate`` folder (or a loaded :class:`~lidar_fg.integrity.calibration.Calibration`)."""

    def __init__(self, dataset: str | Path | Dataset, cfg: DetectConfig | None = None,
                 calibration: str | Path | Calibration | None = None, target: str | None = None,
                 progress: bool = False):
        self.ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
        self.cfg = cfg or DetectConfig(mode="online")
        self.target = self.ds.select(target).target  # an unknown name: InputError listing the targets
        if not len(self.ds.reference):
            raise InputError(f"reference scanner '{self.ds.reference.name}' has no frames", self.ds.reference.where)
        self.calibration = (load_calibration(calibration)[0] if isinstance(calibration, (str, Path))
                            else calibration)
        if self.calibration is not None and not isinstance(self.calibration, Calibration):
            raise ConfigError(f"calibration must be a folder, a calibration.json or a Calibration, got "
                              f"{type(self.calibration).__name__}")
        self.ref = build_reference_models(self.ds.references, self.sync_cfg.pipeline, progress=progress)
        self.origin_world = invert(self.ref.T_map_world)[:3, 3]
        self.nav = navigation(self.ds, self.ref.T_map_world, self.target)
        self.views = [ReferenceViews(m, self.cfg.integrity) for m in self.ref.all_references]
        self.stream: OnlineStream | None = None  # built at the first frame (its initial pose)
        self.n = 0

    @property
    def sync_cfg(self) -> SyncConfig:
        return self.cfg.sync

    def _start(self, frame: Frame) -> OnlineStream:
        # a copy: Recording.from_frames renumbers its frames, and this one keeps its index in the stream
        first = Recording.from_frames(self.target.info, [replace(frame)], gnss=self.target.gnss, ahrs=self.target.ahrs)
        init = initialise_target(self.ref, first, self.sync_cfg.pipeline)
        return OnlineStream(self.ref, init, self.nav, self.sync_cfg, keep_history=False)  # flat memory

    def push(self, frame: Frame) -> LiveResult:
        """One target frame in (stamp order), its estimate and verdict out. A frame that cannot be used gets
        an ``unverifiable`` row with the reason; the stream goes on."""
        t0 = time.perf_counter()
        frame.index, frame.scanner = self.n, self.target.name
        self.n += 1
        try:
            if self.stream is None:
                self.stream = self._start(frame)
            est = self.stream.push(frame)
        except Exception as e:  # (a stream never stops on one frame; the row says why)
            log.warning("frame %d (stamp %d ns): not synchronised: %s", frame.index, frame.stamp_ns, e)
            if self.stream is not None and not self.stream.estimates:
                self.stream = None  # its first frame failed: start again from the next one
            row = SyncRow(frame.index, frame.stamp, status=FrameStatus.UNVERIFIABLE.value, reason=f"failed: {e}")
            return LiveResult(row, IntegrityRow(frame.index), time.perf_counter() - t0)
        lik, pose = self.stream.likelihoods[-1], self.stream.poses[-1]
        row = est.to_sync_row(self.origin_world, self.ref.times, lik.contrast)
        verdict = self._verdict(est, pose)
        return LiveResult(row, verdict, time.perf_counter() - t0, est.pose_covariance, pose.points_sensor)

    def _verdict(self, est, pose) -> IntegrityRow:
        if self.calibration is None:
            return IntegrityRow(est.frame)
        icfg = self.cfg.integrity
        try:
            T = est.T_map_sensor
            rp, rm2 = registration_residuals(pose)
            ev = covering_evidence(est.frame, transform_points(T, pose.points_sensor), T[:3, 3], est.t_est,
                                   reference_judges(self.views, self.stream.init), icfg, rp, rm2)
        except Exception as e:  # (the verdict says unverifiable, the stream goes on)
            log.warning("frame %d: integrity evidence failed: %s", est.frame, e)
            ev = FrameEvidence(est.frame, problem=f"evidence failed: {e}")
        rows, _, _ = decide([ev], None, None, self.calibration, icfg, self.origin_world)
        rows[0].frame = est.frame
        return rows[0]


def write_live_outputs(out: str | Path, results: list[LiveResult], cfg: DetectConfig | None = None,
                       command: str = "live") -> dict[str, Path]:
    """``sync.csv``, ``integrity.csv``, ``trajectory.tum`` and ``detect_config.json`` of a live run's results
    (one row per frame received, in arrival order), marked as this run's outputs."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_id = mark_output(out, command, files=(), complete=False)
    rows = [r.row for r in results]
    paths = {
        "sync": write_sync_csv(out / "sync.csv", rows),
        "integrity": write_integrity_csv(out / "integrity.csv", [r.verdict for r in results]),
        "trajectory": write_trajectory_tum(out / "trajectory.tum", rows),
        "config": (cfg or DetectConfig(mode="online")).save(out / "detect_config.json"),
    }
    mark_output(out, command, files=paths.values(), run_id=run_id)
    return paths
