"""Input and output: dataset folders, frame files, bags, trajectories, GNSS/AHRS, run outputs."""

from lidar_fg.io.dataset import Dataset, DatasetWriter, load_dataset
from lidar_fg.io.frames import FRAME_EXTENSIONS, read_frame, write_frame
from lidar_fg.io.importers import import_bag, import_pcd_folder
from lidar_fg.io.truth import Truth, read_truth

__all__ = [
    "FRAME_EXTENSIONS",
    "Dataset",
    "DatasetWriter",
    "Truth",
    "import_bag",
    "import_pcd_folder",
    "load_dataset",
    "read_frame",
    "read_truth",
    "write_frame",
]
