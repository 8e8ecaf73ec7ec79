"""Rectified stereo pinhole camera model: projection, back-projection and disparity-depth conversion."""

from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np


@dataclass(frozen=True)
class StereoCamera:
    """Rectified stereo pair: left-camera intrinsics in pixels, baseline in metres (right = left shifted +x)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix of the (rectified) left camera, pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def bf(self) -> float:
        """Baseline times focal length in metre-pixels (disparity d = bf / z)."""
        return self.baseline * self.fx

    def project(self, p_c: np.ndarray) -> np.ndarray:
        """Left-image pixels (N, 2) of points (N, 3) in the left camera frame, metres."""
        p = np.asarray(p_c, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)

    def project_stereo(self, p_c: np.ndarray) -> np.ndarray:
        """Stereo measurements (N, 3) = (u_left, v, u_right) in pixels of points (N, 3) in the left frame."""
        p = np.asarray(p_c, dtype=np.float64)
        uv = self.project(p)
        ur = uv[..., 0] - self.bf / p[..., 2]
        return np.concatenate([uv, ur[..., None]], axis=-1)

    def stereo_jacobian(self, p_c: np.ndarray) -> np.ndarray:
        """Jacobians (N, 3, 3) of (u_left, v, u_right) px with respect to points (N, 3) in the left frame, metres."""
        return stereo_jacobian(p_c, self.fx, self.fy, self.bf)

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the left camera frame (metres) from pixels (N, 2) and depths z (N,) in metres."""
        uv = np.asarray(uv, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64)
        x = (uv[..., 0] - self.cx) / self.fx * z
        y = (uv[..., 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=-1)

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Depths z = fx * b / d in metres from disparities in pixels (non-positive disparity gives inf)."""
        d = np.asarray(disparity, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.where(d > 0, self.bf / np.where(d > 0, d, 1.0), np.inf)

    def to_dict(self) -> dict:
        """Plain dict of the parameters (for JSON/YAML)."""
        return asdict(self)


def stereo_jacobian(p_c: np.ndarray, fx: float, fy: float, bf: float) -> np.ndarray:
    """d(u_left, v, u_right)/d(x, y, z) (N, 3, 3) at left-frame points (N, 3) in metres; bf = fx * baseline."""
    p = np.asarray(p_c, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    iz = 1.0 / p[:, 2]
    J = np.zeros((len(p), 3, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * x * iz * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * y * iz * iz
    J[:, 2, 0] = fx * iz
    J[:, 2, 2] = -(fx * x - bf) * iz * iz
    return J


def pose_jacobian(WJp: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pose Jacobians (M, 3, 6), tangent [rot, trans], right perturbation T Exp(d) of the pose T_w_c, from the
    (whitened) point Jacobians W Jp (M, 3, 3) of camera-frame points X (M, 3, metres): X_c(T Exp(d)) = Exp(-d) X_c
    gives W Jp [ [X]x, -I ], and row a of W Jp times [X]x is the cross product a x X."""
    J = np.empty((len(X), 3, 6))
    x, y, z = X[:, None, 0], X[:, None, 1], X[:, None, 2]
    J[:, :, 0] = WJp[:, :, 1] * z - WJp[:, :, 2] * y
    J[:, :, 1] = WJp[:, :, 2] * x - WJp[:, :, 0] * z
    J[:, :, 2] = WJp[:, :, 0] * y - WJp[:, :, 1] * x
    J[:, :, 3:] = -WJp
    return J
