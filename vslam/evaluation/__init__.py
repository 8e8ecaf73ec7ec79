"""Trajectory evaluation: APE/ATE, RPE and the KITTI odometry metric (agreeing with evo and the devkit), reports.

Independent of the SLAM pipeline: it evaluates any pair of vslam.trajectory.Trajectory objects.
"""

from vslam.evaluation.alignment import Alignment, align_trajectory, umeyama
from vslam.evaluation.evaluate import Evaluation, compute_evaluation, evaluate, write_results
from vslam.evaluation.kitti_metric import kitti_metric
from vslam.evaluation.stats import error_statistics

__all__ = [
    "Alignment",
    "align_trajectory",
    "umeyama",
    "Evaluation",
    "compute_evaluation",
    "evaluate",
    "write_results",
    "kitti_metric",
    "error_statistics",
]
