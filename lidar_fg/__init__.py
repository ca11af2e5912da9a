"""lidar_fg: factor-graph time synchronisation and spoof detection for untrusted LiDARs.

Untrusted target scanners (NTP clocks, rough poses) are synchronised against trusted, surveyed,
GNSS-timed reference scanners; every target frame gets a pose, a clock offset and an integrity verdict.

A complete run, on a small simulated recording (any dataset folder will do, ``docs/formats.md``)::

    import lidar_fg

    path = lidar_fg.simulate("rooftop", out="rooftop_ds", frames=6, seed=0, progress=False)
    ds = lidar_fg.load_dataset(path)                     # reference + target recordings, frames read lazily
    run = lidar_fg.synchronise(ds, "offline")            # or "online": causal iSAM2, one update per frame
    lidar_fg.write_outputs("out_sync", run)              # sync.csv, trajectory.tum, summary.json, config.json
    run.rows[0].offset, run.rows[0].offset_sigma, run.rows[0].status

    checked = lidar_fg.detect(ds)                        # one verdict per frame (clean / spoofed / unverifiable)
    lidar_fg.write_detect_outputs("out_detect", checked)  # integrity.csv, tests.csv, calibration.json, ...
    lidar_fg.write_report("out_detect", dataset=path)     # out_detect/report.html

Several targets (a fleet) and several references: :func:`synchronise_targets` (serially, or one Dask task per
target with ``workers=N``) and :func:`write_fleet_outputs` (``OUT/<target>/``; ``docs/scale.md``).

Live use, one frame at a time: :class:`LiveSession` (push a frame, get its estimate and verdict; a ROS 2 adapter
over Zenoh in :mod:`lidar_fg.live.zenoh_ros2`, ``docs/live.md``); the estimator alone: :class:`OnlineSynchronizer`
with :class:`FrameMeasurements` (``docs/estimation.md``). The command line (``lidar-fg --help``) is a thin layer
over these functions.

The names below are imported on first use, so ``import lidar_fg`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from lidar_fg.errors import ConfigError, InputError, LidarFgError
from lidar_fg.types import AhrsSeries, Frame, FrameStatus, GnssSeries, Recording, ScannerInfo

__version__ = "0.1.0"

#: the top-level API, imported on first use: name -> module that defines it
_LAZY = {
    "load_dataset": "lidar_fg.io.dataset",
    "Dataset": "lidar_fg.io.dataset",
    "simulate": "lidar_fg.sim",
    "SyncConfig": "lidar_fg.sync",
    "synchronise": "lidar_fg.sync",
    "write_outputs": "lidar_fg.sync",
    "synchronise_targets": "lidar_fg.fleet",
    "write_fleet_outputs": "lidar_fg.fleet",
    "DetectConfig": "lidar_fg.integrity",
    "detect": "lidar_fg.integrity",
    "write_detect_outputs": "lidar_fg.integrity",
    "load_calibration": "lidar_fg.integrity",
    "write_report": "lidar_fg.report",
    "OnlineSynchronizer": "lidar_fg.estimation",
    "FrameMeasurements": "lidar_fg.estimation",
    "LiveSession": "lidar_fg.live",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'lidar_fg' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "AhrsSeries",
    "ConfigError",
    "Frame",
    "FrameStatus",
    "GnssSeries",
    "InputError",
    "LidarFgError",
    "Recording",
    "ScannerInfo",
    "__version__",
    *_LAZY,
]
