"""Integrity (spoof detection): attacks are injected by :mod:`lidar_fg.attacks`; the tests live here.

    from lidar_fg.integrity import detect, write_detect_outputs
    run = detect(load_dataset("ds"))        # one verdict per target frame, family-wise alpha = 0.01
    write_detect_outputs("out", run)        # integrity.csv, tests.csv, suspects.json, sync.csv, summary.json

Modules: :mod:`.stats` (nulls calibrated on data, BH), :mod:`.spatial` (free space, missing returns,
residuals), :mod:`.temporal` (offset track: likelihood ratio, CUSUM; duplicates), :mod:`.detect` (driver).
The page of a run is :mod:`lidar_fg.report`; metrics against truth are :mod:`lidar_fg.metrics.integrity`.
"""

from lidar_fg.integrity.calibration import Calibration, load_calibration
from lidar_fg.integrity.config import TESTS, DetectConfig, IntegrityConfig
from lidar_fg.integrity.detect import IntegrityRun, calibrate, detect, fit_calibration, write_detect_outputs

__all__ = [
    "TESTS",
    "Calibration",
    "DetectConfig",
    "IntegrityConfig",
    "IntegrityRun",
    "calibrate",
    "detect",
    "fit_calibration",
    "load_calibration",
    "write_detect_outputs",
]
