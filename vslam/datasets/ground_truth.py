"""Ground truth for a sequence from a pose file, aligned to the sequence's frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.datasets.base import check_increasing
from vslam.errors import VslamError
from vslam.trajectory.core import Trajectory
from vslam.trajectory.io import detect_format, read_trajectory
from vslam.trajectory.sync import nearest_stamps

# Largest |t_gt - t_frame| (s) accepted when a time-stamped ground truth is matched to frames.
DEFAULT_MAX_DIFF_S = 0.01


def ground_truth_for_frames(
    path: str | Path, frame_times: np.ndarray, max_diff: float = DEFAULT_MAX_DIFF_S
) -> tuple[Trajectory, np.ndarray, str]:
    """(trajectory, frame indices, file format) of ground truth poses matched to frames, frame timestamps in s.

    A KITTI pose file has no timestamps: it must hold exactly one pose per frame. A TUM or EuRoC file (timestamps
    increasing) is associated by timestamp (nearest within `max_diff` s); frames without a ground-truth pose are left out,
    so the returned trajectory carries the *frame* timestamps of the frames that have one, in frame order.
    """
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: ground-truth file not found; check the --gt path")
    frame_times = np.asarray(frame_times, dtype=np.float64)
    fmt = detect_format(path)
    if fmt == "kitti":
        gt = read_trajectory(path, "kitti")
        if len(gt) != len(frame_times):
            raise VslamError(
                f"{path} has {len(gt)} poses but the sequence has {len(frame_times)} frames; a KITTI pose file "
                "as ground truth needs exactly one pose per frame"
            )
        return Trajectory(frame_times.copy(), gt.poses), np.arange(len(frame_times)), fmt
    gt = read_trajectory(path, fmt)
    check_increasing(gt.timestamps, path, "ground-truth timestamp")
    # Per frame the nearest ground-truth stamp (not evo's shorter-trajectory base): each frame gets at most one pose.
    i_frame, i_gt = nearest_stamps(frame_times, gt.timestamps, max_diff)
    if len(i_frame) == 0:
        raise VslamError(
            f"{path}: no ground-truth timestamp lies within {max_diff} s of a frame timestamp "
            f"(ground truth {gt.timestamps[0]:.3f}..{gt.timestamps[-1]:.3f} s, frames "
            f"{frame_times[0]:.3f}..{frame_times[-1]:.3f} s); check that both use the same clock in seconds"
        )
    return Trajectory(frame_times[i_frame], gt.poses[i_gt]), i_frame, fmt
