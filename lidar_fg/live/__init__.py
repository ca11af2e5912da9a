"""Live use: a target stream pushed frame by frame (:class:`LiveSession`), and a ROS 2 adapter over Zenoh that
needs no ROS installation (:mod:`lidar_fg.live.zenoh_ros2`). ``docs/live.md``."""

from lidar_fg.live.session import LiveResult, LiveSession

__all__ = ["LiveResult", "LiveSession"]
