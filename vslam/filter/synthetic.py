"""Synthetic worlds with known noise for the filter: a stereo camera driven around a loop through a field of
points, exact stereo measurements plus Gaussian pixel noise, and noisy odometry steps (math + numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.filter.stereo_model import StereoObservations, camera_points
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import make_pose, se3_exp, se3_inverse
from vslam.geometry.so3 import so3_exp

SYNTHETIC_CAMERA = StereoCamera(fx=450.0, fy=450.0, cx=320.0, cy=240.0, baseline=0.5, width=640, height=480)


@dataclass
class SyntheticRun:
    """True poses T_w_c (N, 4, 4), world points (L, 3), per-frame observations and noisy odometry steps
    (N-1, 4, 4: the step from frame k-1 to k times Exp of the control noise)."""

    camera: StereoCamera
    poses: np.ndarray
    points: np.ndarray
    observations: list[StereoObservations]
    controls: np.ndarray


def loop_poses(n: int, radius: float = 12.0, laps: float = 1.0) -> np.ndarray:
    """Poses T_w_c (n, 4, 4) driving a horizontal circle (world y down, as the camera's) looking along the path."""
    a = np.linspace(0.0, 2 * np.pi * laps, n, endpoint=False)
    T = np.zeros((n, 4, 4))
    for k, ak in enumerate(a):
        c = np.array([radius * np.sin(ak), 0.0, radius * (1 - np.cos(ak))])
        R = so3_exp(np.array([0.0, -ak, 0.0]))  # yaw about -y turns the camera's z along the tangent
        T[k] = make_pose(R, c)
    return T


def simulate(n: int = 120, n_points: int = 600, pixel_sigma: float = 1.0, disparity_sigma: float = 0.35,
             rot_sigma_rad: float = np.radians(0.05), trans_sigma: float = 0.01, seed: int = 0,
             camera: StereoCamera = SYNTHETIC_CAMERA, max_depth: float = 30.0, laps: float = 1.0) -> SyntheticRun:
    """A loop of n frames through n_points points (a ring of walls around the path), measured with the given
    1-sigma pixel and disparity noise, and odometry steps with the given rotation / translation noise."""
    rng = np.random.default_rng(seed)
    poses = loop_poses(n, laps=laps)
    ang = rng.uniform(0, 2 * np.pi, n_points)
    rad = 12.0 + rng.choice([-1, 1], n_points) * rng.uniform(4.0, 9.0, n_points)
    pts = np.column_stack([rad * np.sin(ang), rng.uniform(-3.0, 2.0, n_points), 12.0 - rad * np.cos(ang)])
    obs = []
    for T in poses:
        X_c = camera_points(T, pts)
        z = camera.project_stereo(np.where(X_c[:, 2:3] > 0.1, X_c, 1.0))
        vis = (X_c[:, 2] > 0.5) & (X_c[:, 2] < max_depth) & (z[:, 0] >= 0) & (z[:, 0] < camera.width) \
            & (z[:, 2] >= 0) & (z[:, 1] >= 0) & (z[:, 1] < camera.height)
        idx = np.flatnonzero(vis)
        m = len(idx)
        e = rng.normal(0.0, pixel_sigma, (m, 2))
        ed = rng.normal(0.0, disparity_sigma, m)
        zl = z[idx, :2] + e
        ur = z[idx, 2] + e[:, 0] - ed  # u_r = u_l - d: shares u_l's keypoint noise, adds the disparity noise
        obs.append(StereoObservations(idx.astype(np.int64), zl, ur, np.full(m, pixel_sigma),
                                      np.full(m, disparity_sigma), np.ones(m, bool)))
    steps = se3_inverse(poses[:-1]) @ poses[1:]
    w = np.column_stack([rng.normal(0, rot_sigma_rad, (n - 1, 3)), rng.normal(0, trans_sigma, (n - 1, 3))])
    controls = steps @ se3_exp(-w)  # the true step is control Exp(w)
    return SyntheticRun(camera, poses, pts, obs, controls)
