"""Rectified stereo measurements of 3-D points: (u_l, v, u_r) pixels, their Jacobians with respect to the pose
(tangent [rotation, translation], right perturbation of T_w_c) and the world point, and the inverse model that
initialises a landmark from one stereo measurement."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.geometry.camera import StereoCamera, pose_jacobian, stereo_jacobian
from vslam.geometry.so3 import hat


@dataclass
class StereoObservations:
    """One frame's measurements of landmarks named by map-point ids (M,): rectified left pixels uv (M, 2), right
    column u_right (M,) px (used where `stereo`), 1-sigma keypoint noise sigma_px (M,) and disparity noise sigma_d
    (M,) px; `stereo` False: (u_l, v) only (far point or no right match)."""

    ids: np.ndarray
    uv: np.ndarray
    u_right: np.ndarray
    sigma_px: np.ndarray
    sigma_d: np.ndarray
    stereo: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, idx: np.ndarray) -> "StereoObservations":
        """The observations selected by an index array or mask."""
        return StereoObservations(self.ids[idx], self.uv[idx], self.u_right[idx], self.sigma_px[idx],
                                  self.sigma_d[idx], self.stereo[idx])

    @property
    def z(self) -> np.ndarray:
        """Measurements (M, 3) (u_l, v, u_r) px (u_r nan where not stereo)."""
        return np.column_stack([self.uv, np.where(self.stereo, self.u_right, np.nan)])

    def covariance(self) -> np.ndarray:
        """Covariances (M, 3, 3) px^2 of (u_l, v, u_r): u_r = u_l - d shares u_l's keypoint noise and adds the
        disparity noise (the front-end's model); a unit placeholder in the u_r row where not stereo."""
        s2 = self.sigma_px ** 2
        S = np.zeros((len(s2), 3, 3))
        S[:, 0, 0] = S[:, 1, 1] = s2
        S[:, 0, 2] = S[:, 2, 0] = np.where(self.stereo, s2, 0.0)
        S[:, 2, 2] = np.where(self.stereo, s2 + self.sigma_d ** 2, 1.0)
        return S


def camera_points(T_w_c: np.ndarray, X_w: np.ndarray) -> np.ndarray:
    """Points (M, 3) in the camera frame (m) of world points X_w (M, 3) seen from pose T_w_c."""
    R, t = T_w_c[:3, :3], T_w_c[:3, 3]
    return (X_w - t) @ R


def predict_stereo(camera: StereoCamera, T_w_c: np.ndarray, X_w: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted (u_l, v, u_r) (M, 3) px of world points X_w (M, 3) from T_w_c, with Jacobians (M, 3, 6) with
    respect to the pose's right perturbation [rot, trans] and (M, 3, 3) with respect to X_w, and the camera-frame
    points (M, 3)."""
    X_c = camera_points(T_w_c, X_w)
    z = camera.project_stereo(X_c)
    Jp = stereo_jacobian(X_c, camera.fx, camera.fy, camera.bf)
    H_pose = pose_jacobian(Jp, X_c)
    H_point = Jp @ T_w_c[:3, :3].T
    return z, H_pose, H_point, X_c


def landmarks_from_stereo(camera: StereoCamera, T_w_c: np.ndarray, z: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (M, 3) m triangulated from stereo measurements z (M, 3) = (u_l, v, u_r) px at pose T_w_c, with
    their Jacobians (M, 3, 6) with respect to the pose's right perturbation and (M, 3, 3) with respect to z."""
    u, v, ur = z[:, 0], z[:, 1], z[:, 2]
    d = u - ur
    depth = camera.bf / d
    X_c = camera.backproject(z[:, :2], depth)
    # d depth / d(u, ur) = -+ bf / d^2; x = (u - cx) depth / fx, y = (v - cy) depth / fy.
    dz_du = -camera.bf / d ** 2
    G = np.zeros((len(z), 3, 3))
    xn, yn = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    G[:, 0, 0] = depth / camera.fx + xn * dz_du
    G[:, 0, 2] = -xn * dz_du
    G[:, 1, 0] = yn * dz_du
    G[:, 1, 1] = depth / camera.fy
    G[:, 1, 2] = -yn * dz_du
    G[:, 2, 0] = dz_du
    G[:, 2, 2] = -dz_du
    R = T_w_c[:3, :3]
    X_w = X_c @ R.T + T_w_c[:3, 3]
    # X_w(T Exp(d)) = R (X_c + w x X_c + v): d X_w / d[w, v] = R [-[X_c]x, I].
    J_pose = np.zeros((len(z), 3, 6))
    J_pose[:, :, :3] = -R @ hat(X_c)
    J_pose[:, :, 3:] = R
    return X_w, J_pose, R @ G
