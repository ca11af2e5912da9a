"""Input and output: dataset folders, frame files, bags, trajectories, GNSS/AHRS, run outputs."""

from lidar_fg.io.dataset import Dataset, DatasetWriter, Truth, load_dataset, read_truth
from lidar_fg.io.frames import FRAME_EXTENSIONS, read_frame, write_frame

__all__ = [
    "FRAME_EXTENSIONS",
    "Dataset",
    "DatasetWriter",
    "Truth",
    "load_dataset",
    "read_frame",
    "read_truth",
    "write_frame",
]
