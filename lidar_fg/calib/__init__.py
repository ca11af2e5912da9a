"""Calibration of real rigs: target extrinsics refined against the reference LiDAR (:mod:`.extrinsic`;
method: ``docs/integrity_real.md``).

    from lidar_fg.calib import refine_extrinsic
    ex = refine_extrinsic(reference_points, target_points, T_reference_sensor_rough)   # ex.T, ex.summary()
"""

from lidar_fg.calib.extrinsic import (
    Extrinsic,
    extrinsic_checks,
    extrinsic_spread,
    gicp_refine,
    ground_planes,
    refine_extrinsic,
    yaw_scan,
)

__all__ = ["Extrinsic", "extrinsic_checks", "extrinsic_spread", "gicp_refine", "ground_planes", "refine_extrinsic",
           "yaw_scan"]
