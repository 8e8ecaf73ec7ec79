"""Stereo sequences on disk (KITTI odometry, KITTI raw, EuRoC MAV, a folder + calib.yaml) as rectified frames.

`open_sequence(path, fmt=None, gt=None)` detects the format and returns a `Sequence`: len(), indexing and
iteration give `StereoFrame(index, timestamp, left, right)` (uint8 grey, rectified, left is the reference),
`.camera` is the rectified `StereoCamera` and `.ground_truth` an optional `Trajectory` of left-camera poses.
"""

from vslam.datasets.base import Sequence, StereoFrame
from vslam.datasets.detect import FORMATS, detect_dataset_format, open_sequence

__all__ = ["Sequence", "StereoFrame", "FORMATS", "detect_dataset_format", "open_sequence"]
