"""Camera trajectory of the sample: one smooth counter-clockwise loop of the ring road plus a little overlap.

Poses are T_s_c (camera to scene frame; scene frame x east, y north, z up). The camera frame is KITTI's/OpenCV's:
x right, y down, z forward. `relative_to_first` turns them into KITTI ground truth (first pose identity).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from vslam.geometry.se3 import make_pose, se3_inverse
from vslam.geometry.so3 import so3_exp
from vslam.simulation.scene import CityBlockLayout, resample_closed, rounded_rect_points


def loop_path(layout: CityBlockLayout, smoothing_m: float = 3.0, step: float = 0.05) -> np.ndarray:
    """Closed, curvature-continuous lane path (N, 2) in metres, counter-clockwise, starting mid south straight."""
    hx, hy = layout.lane_half
    pts = resample_closed(rounded_rect_points(hx, hy, layout.corner_radius, step), step)
    # Periodic Gaussian smoothing removes the curvature jump where straights meet arcs (a real car steers smoothly).
    pts = gaussian_filter1d(pts, smoothing_m / step, axis=0, mode="wrap")
    pts = resample_closed(pts, step)
    start = np.argmin(np.abs(pts[:, 0]) + 10.0 * (pts[:, 1] > 0))  # x = 0 on the south side
    return np.roll(pts, -start, axis=0)


def path_length(path: np.ndarray) -> float:
    """Length in metres of the closed polyline `path` (N, 2)."""
    return float(np.linalg.norm(np.diff(np.vstack([path, path[:1]]), axis=0), axis=1).sum())


def drive_loop(
    layout: CityBlockLayout,
    n_frames: int = 200,
    rate_hz: float = 10.0,
    overlap_m: float = 12.0,
    height_m: float = 1.6,
    speed_variation: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) s and camera poses T_s_c (N, 4, 4): one full loop plus overlap_m metres, speed ~constant."""
    path = loop_path(layout)
    perimeter = path_length(path)
    closed = np.vstack([path, path[:1]])
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    # Distance travelled: monotone, speed varies smoothly by +-speed_variation around the mean (2 cycles).
    x = np.linspace(0.0, 1.0, n_frames)
    k = 2
    dist = (perimeter + overlap_m) * (x + speed_variation / (2 * np.pi * k) * np.sin(2 * np.pi * k * x))

    def point(d: np.ndarray) -> np.ndarray:
        d = np.mod(d, perimeter)
        return np.column_stack([np.interp(d, s_path, closed[:, 0]), np.interp(d, s_path, closed[:, 1])])

    xy = point(dist)
    tangent = point(dist + 0.25) - point(dist - 0.25)
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    t = np.arange(n_frames) / rate_hz
    # Small smooth pitch/roll/height oscillations (suspension), so the motion is not perfectly planar.
    pitch = np.deg2rad(0.4) * np.sin(2 * np.pi * t / 2.7)
    roll = np.deg2rad(0.25) * np.sin(2 * np.pi * t / 3.9 + 1.0)
    z = height_m + 0.02 * np.sin(2 * np.pi * t / 1.9)
    c, s = np.cos(yaw), np.sin(yaw)
    zero = np.zeros_like(yaw)
    # Columns: camera x (right), y (down), z (forward) in scene coordinates for a level camera heading `yaw`.
    R_level = np.stack([np.stack([s, -c, zero], -1), np.stack([zero, zero, zero - 1], -1),
                        np.stack([c, s, zero], -1)], axis=-1)
    R = R_level @ so3_exp(np.column_stack([pitch, zero, zero])) @ so3_exp(np.column_stack([zero, zero, roll]))
    return t, make_pose(R, np.column_stack([xy, z]))


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) re-expressed in the frame of the first one (KITTI ground truth: first pose identity)."""
    rel = se3_inverse(poses[0])[None] @ poses
    rel[0] = np.eye(4)  # exactly, not up to round-off
    return rel
