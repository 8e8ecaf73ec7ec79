"""Trajectory type (timestamps + T_w_c poses), its file formats and timestamp association."""

from vslam.trajectory.core import Trajectory
from vslam.trajectory.io import (
    detect_format,
    read_trajectory,
    write_trajectory,
    read_kitti,
    write_kitti,
    read_tum,
    write_tum,
    read_euroc,
    write_euroc,
)
from vslam.trajectory.sync import associate, associate_trajectories

__all__ = [
    "Trajectory",
    "detect_format",
    "read_trajectory",
    "write_trajectory",
    "read_kitti",
    "write_kitti",
    "read_tum",
    "write_tum",
    "read_euroc",
    "write_euroc",
    "associate",
    "associate_trajectories",
]
