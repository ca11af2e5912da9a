"""Factor-graph estimation (``docs/design.md`` section 4): factors, batch smoother, online iSAM2 synchroniser,
Kalman clock.

    from lidar_fg.estimation import OnlineSynchronizer, Smoother, FrameMeasurements, Navigation
    sync = OnlineSynchronizer(nav=Navigation(gnss=gnss_map, lever_arm_sensor=lever, ahrs=ahrs))
    for m in measurements:                      # one FrameMeasurements per target frame
        row = sync.push_target(m).to_sync_row(origin_world)
    result = Smoother(nav=nav).run(measurements)   # offline: smoothed poses, offsets, covariances
"""

from lidar_fg.estimation.clock import ClockConfig, ClockPrediction, ClockTracker, GateResult
from lidar_fg.estimation.estimate import FrameEstimate, frame_status
from lidar_fg.estimation.factors import FactorBuilder, FactorConfig
from lidar_fg.estimation.measurements import FrameMeasurements, GnssTrack, Navigation
from lidar_fg.estimation.online import OnlineConfig, OnlineSynchronizer
from lidar_fg.estimation.smoother import Smoother, SmootherConfig, SmootherResult

__all__ = [
    "ClockConfig", "ClockPrediction", "ClockTracker", "FactorBuilder", "FactorConfig", "FrameEstimate",
    "FrameMeasurements", "GateResult", "GnssTrack", "Navigation", "OnlineConfig", "OnlineSynchronizer", "Smoother",
    "SmootherConfig", "SmootherResult", "frame_status",
]
