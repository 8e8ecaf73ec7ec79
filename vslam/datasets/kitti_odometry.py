"""KITTI odometry layout: <root>/sequences/NN/{image_0,image_1 | image_2,image_3}, calib.txt, times.txt, poses/NN.txt.

Grey pair image_0/image_1 (projections P0/P1) is used when present, else the colour pair image_2/image_3
(P2/P3, converted to grey). Images are already rectified. Ground truth is <root>/poses/NN.txt (cam0 poses)
when present, or a file given as `gt`. With the colour pair the poses are re-expressed for cam2 (the left
camera then), T_w_c2 = T_c2_c0 · T_w_c0 · T_c0_c2, so the first pose stays the identity.
Timestamps come from times.txt (seconds from the start); without it, nominal 10 Hz (0, 0.1, ...).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vslam.datasets.base import (
    ImagePairSequence,
    first_image,
    list_images,
    pair_images,
    read_text,
    read_times,
    require_dir,
    require_file,
)
from vslam.datasets.ground_truth import ground_truth_for_frames
from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.trajectory.core import Trajectory
from vslam.trajectory.io import read_kitti

NOMINAL_RATE_HZ = 10.0


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """All 'KEY: v1 v2 ...' rows of a KITTI calibration file as float arrays (no reshaping)."""
    require_file(path, "KITTI calibration")
    out: dict[str, np.ndarray] = {}
    for line in read_text(path, "KITTI calibration").splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            # Non-numeric rows (e.g. calib_time in calib_cam_to_cam.txt) are not needed.
            continue
    return out


def projection(calib: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    """3x4 projection matrix `key` of a KITTI calibration; VslamError naming the file when absent or malformed."""
    if key not in calib:
        raise VslamError(f"{path}: no '{key}:' row; a KITTI calibration needs {key} (3x4 projection, 12 numbers)")
    v = calib[key]
    if v.size != 12:
        raise VslamError(f"{path}: row '{key}:' has {v.size} numbers, expected 12 (3x4 projection matrix)")
    if not np.all(np.isfinite(v)):
        raise VslamError(f"{path}: row '{key}:' holds NaN or infinite numbers; restore the calibration file")
    P = v.reshape(3, 4)
    for name, value in (("fx", P[0, 0]), ("fy", P[1, 1])):
        if not value > 0:
            raise VslamError(f"{path}: row '{key}:' has focal length {name} = {value:g}, which must be positive; "
                             "the calibration is wrong")
    if abs(np.linalg.det(P[:, :3])) < 1e-12 * P[0, 0] * P[1, 1] or not np.allclose(P[2, :3], [0, 0, 1], atol=1e-6):
        raise VslamError(f"{path}: row '{key}:' is not a rectified projection (K [R | t] with the third row "
                         "[0 0 1 tz]); use the calibration of this sequence")
    return P


def stereo_camera_from_projections(
    P_left: np.ndarray, P_right: np.ndarray, width: int, height: int, path: Path
) -> StereoCamera:
    """Rectified StereoCamera from two KITTI projections; baseline (P_l[0,3] - P_r[0,3]) / fx must be > 0 m, the
    focal lengths positive and the principal point inside the width x height image (px)."""
    fx = float(P_left[0, 0])
    if not fx > 0 or not P_right[0, 0] > 0:
        raise VslamError(f"{path}: focal length fx = {fx} is not positive; the calibration is wrong")
    cx, cy = float(P_left[0, 2]), float(P_left[1, 2])
    if not (0 < cx < width and 0 < cy < height):
        raise VslamError(
            f"{path}: principal point ({cx:g}, {cy:g}) px lies outside the {width}x{height} images; the "
            "calibration is for another camera or image size: use this sequence's calibration"
        )
    baseline = float((P_left[0, 3] - P_right[0, 3]) / P_right[0, 0])
    if not baseline > 0:
        raise VslamError(
            f"{path}: stereo baseline {baseline:.6g} m is not positive (from the projections' [0,3] entries); "
            "the right camera must lie to the right of the left one: check the calibration or swap left and right"
        )
    return StereoCamera(fx, float(P_left[1, 1]), float(P_left[0, 2]), float(P_left[1, 2]), baseline, width, height)


def _find_sequence_dir(path: Path) -> Path:
    """The sequence folder (holding calib.txt) from either itself or a root with exactly one sequences/NN."""
    if (path / "calib.txt").is_file() or any((path / d).is_dir() for d in ("image_0", "image_2")):
        return path
    seqs = path / "sequences"
    if seqs.is_dir():
        found = sorted(d for d in seqs.iterdir() if d.is_dir())
        if len(found) == 1:
            return found[0]
        names = ", ".join(d.name for d in found) or "none"
        raise VslamError(
            f"{path}: {len(found)} sequences under {seqs} ({names}); pass one sequence folder, "
            f"e.g. {seqs / (found[0].name if found else '00')}"
        )
    raise VslamError(f"{path}: not a KITTI odometry sequence (no calib.txt, image_0/ or sequences/); check the path")


class KittiOdometry(ImagePairSequence):
    """A KITTI odometry sequence; `path` is the sequence folder or a root with a single sequences/NN."""

    format = "kitti_odometry"

    def __init__(self, path: str | Path, gt: str | Path | None = None) -> None:
        root = require_dir(Path(path), "KITTI odometry sequence")
        self.path = _find_sequence_dir(root)
        calib_path = self.path / "calib.txt"
        calib = read_kitti_calib(calib_path)
        for key in ("P0", "P1"):
            if key not in calib:
                projection(calib, key, calib_path)  # names the missing row before any other row is checked
        P0 = projection(calib, "P0", calib_path)
        P1 = projection(calib, "P1", calib_path)
        if (self.path / "image_0").is_dir() or not (self.path / "image_2").is_dir():
            left_dir, right_dir = self.path / "image_0", self.path / "image_1"
            P_left, P_right = P0, P1
        else:
            left_dir, right_dir = self.path / "image_2", self.path / "image_3"
            P_left, P_right = projection(calib, "P2", calib_path), projection(calib, "P3", calib_path)
        require_dir(left_dir, "left images")
        require_dir(right_dir, "right images")
        self._left, self._right = pair_images(list_images(left_dir), list_images(right_dir), left_dir, right_dir)
        first = first_image(self._left)
        self._shape = first.shape
        self.camera = stereo_camera_from_projections(P_left, P_right, first.shape[1], first.shape[0], calib_path)

        times_path = self.path / "times.txt"
        self.timestamps_nominal = not times_path.is_file()
        if self.timestamps_nominal:
            self._times = np.arange(len(self._left), dtype=np.float64) / NOMINAL_RATE_HZ
        else:
            self._times = read_times(times_path, len(self._left))

        # The left camera's offset from cam0 (zero for the grey pair), used to re-express cam0 ground truth.
        t_left = np.linalg.solve(P_left[:, :3], P_left[:, 3]) - np.linalg.solve(P0[:, :3], P0[:, 3])
        self._T_left_cam0 = np.eye(4)
        self._T_left_cam0[:3, 3] = t_left
        self.ground_truth = self._load_ground_truth(gt)

    def _load_ground_truth(self, gt: str | Path | None) -> Trajectory | None:
        """cam0 poses from `gt` or <root>/poses/NN.txt, expressed for the left camera; None when there are none."""
        if gt is not None:
            traj, self.ground_truth_frames, _ = ground_truth_for_frames(gt, self._times)
        else:
            poses_file = self.path.parent.parent / "poses" / f"{self.path.name}.txt"
            if not poses_file.is_file():
                return None
            traj = read_kitti(poses_file)
            if len(traj) != len(self):
                raise VslamError(
                    f"{poses_file} has {len(traj)} poses but the sequence has {len(self)} frames; "
                    "the ground truth needs one pose per frame"
                )
            traj = Trajectory(self._times.copy(), traj.poses)
            self.ground_truth_frames = np.arange(len(self))
        if np.any(self._T_left_cam0[:3, 3] != 0):
            T = self._T_left_cam0
            T_inv = np.linalg.inv(T)
            traj = Trajectory(traj.timestamps, T @ traj.poses @ T_inv)
        return traj
