"""lidar_fg: factor-graph time synchronisation and spoof detection for untrusted LiDARs.

Untrusted target scanners (NTP clocks, rough poses) are synchronised against trusted, surveyed,
GNSS-timed reference scanners; every target frame gets a pose, a clock offset and an integrity verdict.
"""

from lidar_fg.errors import ConfigError, InputError, LidarFgError
from lidar_fg.types import AhrsSeries, Frame, FrameStatus, GnssSeries, Recording, ScannerInfo

__version__ = "0.1.0"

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
]
