"""A generic stereo folder: <dir>/left/, <dir>/right/ (images, paired by sorted name), <dir>/calib.yaml,
optional <dir>/times.txt (seconds, one a line; without it nominal 10 Hz: 0, 0.1, ...), optional ground truth.

calib.yaml is what `vslam calibrate` writes, read by `vslam.datasets.calib_yaml.read_calib_yaml` (format there and
in calib/README.md). When both D are zero, R is the identity, T lies along x and both K are equal, the images are
taken as already rectified (no remap); otherwise they are remapped with the file's rectification (computed with
cv2.stereoRectify, alpha=0, CALIB_ZERO_DISPARITY, when the file has none).
Ground truth (`gt`, else <dir>/ground_truth.txt when present) holds poses of the left camera; when the images are
rectified on load they are turned into the rectified left camera, T_w_c · [R1^T | 0].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.datasets.base import (
    ImagePairSequence,
    first_image,
    list_images,
    pair_images,
    read_times,
    require_dir,
)
from vslam.datasets.calib_yaml import read_calib_yaml
from vslam.datasets.ground_truth import ground_truth_for_frames
from vslam.datasets.rectify import StereoRectification, StereoRectifier
from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.trajectory.core import Trajectory

NOMINAL_RATE_HZ = 10.0


def camera_from_rectification(rect: StereoRectification, size: tuple[int, int], path: Path) -> StereoCamera:
    """Rectified StereoCamera from P1, P2: baseline -P2[0,3]/P2[0,0] metres, which must be > 0."""
    P1, P2 = rect.P1, rect.P2
    if not (np.all(np.isfinite(P1)) and np.all(np.isfinite(P2)) and P1[0, 0] > 0 and P1[1, 1] > 0 and P2[0, 0] > 0):
        raise VslamError(f"{path}: the rectification's projections P1, P2 are not finite with positive focal lengths; "
                         "recalibrate, or delete the 'rectification' entry to let vslam compute it")
    baseline = float(-P2[0, 3] / P2[0, 0])
    if not baseline > 0:
        raise VslamError(
            f"{path}: stereo baseline {baseline:.6g} m (-P2[0,3]/P2[0,0]) is not positive; the right camera must be "
            "to the right of the left one: swap left/ and right/ or recalibrate"
        )
    if abs(P2[1, 3]) > 1e-9 * abs(P2[0, 3]) + 1e-12:
        raise VslamError(f"{path}: the rectification is vertical (P2[1,3] != 0); only side-by-side stereo is supported")
    if abs(P1[0, 2] - P2[0, 2]) > 1e-6:
        raise VslamError(
            f"{path}: P1 and P2 have different cx ({P1[0, 2]:.3f} vs {P2[0, 2]:.3f}); rectify with "
            "CALIB_ZERO_DISPARITY, or delete the 'rectification' entry to let vslam compute it"
        )
    return StereoCamera(float(P1[0, 0]), float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2]), baseline, size[0], size[1])


class StereoFolder(ImagePairSequence):
    """A folder with left/, right/ and calib.yaml (see the module docstring); rectified on load when needed."""

    format = "folder"

    def __init__(self, path: str | Path, gt: str | Path | None = None) -> None:
        self.path = require_dir(Path(path), "stereo folder with left/, right/ and calib.yaml")
        left_dir = require_dir(self.path / "left", "left images")
        right_dir = require_dir(self.path / "right", "right images")
        self._left, self._right = pair_images(list_images(left_dir), list_images(right_dir), left_dir, right_dir)
        calib_path = self.path / "calib.yaml"
        self.calibration = read_calib_yaml(calib_path)
        c = self.calibration
        size = c.image_size
        first = first_image(self._left)
        if (first.shape[1], first.shape[0]) != size:
            raise VslamError(
                f"{left_dir}: images are {first.shape[1]}x{first.shape[0]} but {calib_path} has image_size "
                f"{size[0]}x{size[1]}; use the calibration of this camera"
            )
        self._shape = first.shape
        self._rectifier: StereoRectifier | None = None
        if c.is_rectified():
            # Already rectified images keep their own K: the file's (or a recomputed) rectification is not applied.
            rect = StereoRectification(np.eye(3), np.eye(3), np.column_stack([c.K1, np.zeros(3)]),
                                       np.column_stack([c.K2, c.K2 @ c.T]))
        else:
            rect = c.rectification()
            self._rectifier = StereoRectifier(c.K1, c.D1, c.K2, c.D2, rect, size, size, str(calib_path))
        self.rectified_on_load = self._rectifier is not None
        self.camera = camera_from_rectification(rect, size, calib_path)

        times_path = self.path / "times.txt"
        self.timestamps_nominal = not times_path.is_file()
        if self.timestamps_nominal:
            self._times = np.arange(len(self._left), dtype=np.float64) / NOMINAL_RATE_HZ
        else:
            self._times = read_times(times_path, len(self._left))

        if gt is None and (self.path / "ground_truth.txt").is_file():
            gt = self.path / "ground_truth.txt"
        if gt is not None:
            traj, self.ground_truth_frames, _ = ground_truth_for_frames(gt, self._times)
            T_c_rect = np.eye(4)
            T_c_rect[:3, :3] = rect.R1.T
            self.ground_truth = Trajectory(traj.timestamps, traj.poses @ T_c_rect)
