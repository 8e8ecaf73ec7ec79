"""SE(3) on 4x4 homogeneous matrices, batched over leading axes; tangent order [rotation, translation]."""

from __future__ import annotations

import math

import numba
import numpy as np

from vslam.geometry.so3 import hat, so3_exp, so3_log


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 poses (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3) in metres."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


@numba.njit(cache=True, nogil=True)
def _inverse_one(T: np.ndarray) -> np.ndarray:
    """Inverse (4, 4) of one pose (4, 4): (R^T, -R^T t)."""
    out = np.zeros((4, 4))
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    out[3, 3] = 1.0
    return out


@numba.njit(cache=True, nogil=True)
def _exp_one(xi: np.ndarray) -> np.ndarray:
    """Pose (4, 4) from one tangent vector (6,) [omega, v]: Rodrigues and V(omega) v, the series of so3_exp and
    _v_matrix below 1e-10 rad^2."""
    wx, wy, wz = xi[0], xi[1], xi[2]
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-10:
        a, b, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        t = math.sqrt(t2)
        a, b, c = math.sin(t) / t, (1.0 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t)
    W = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    out = np.zeros((4, 4))
    for i in range(3):
        acc = 0.0
        for j in range(3):
            ww = W[i, 0] * W[0, j] + W[i, 1] * W[1, j] + W[i, 2] * W[2, j]  # [w]x^2
            eye = 1.0 if i == j else 0.0
            out[i, j] = eye + a * W[i, j] + b * ww
            acc += (eye + b * W[i, j] + c * ww) * xi[3 + j]
        out[i, 3] = acc
    out[3, 3] = 1.0
    return out


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse poses (..., 4, 4) using the rigid structure (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):  # one pose: a compiled pass (the batched path costs tens of us in numpy calls)
        return _inverse_one(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def se3_compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Products A @ B of pose batches (..., 4, 4)."""
    return np.asarray(A, dtype=np.float64) @ np.asarray(B, dtype=np.float64)


def _v_matrix(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3), V(w) = I + b [w]x + c [w]x^2, shape (..., 3, 3)."""
    theta2 = np.sum(w * w, axis=-1)
    small = theta2 < 1e-10
    theta = np.sqrt(np.where(small, 1.0, theta2))
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (theta * theta))
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - np.sin(theta)) / (theta**3))
    W = hat(w)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def _v_inverse(w: np.ndarray) -> np.ndarray:
    """Inverse of the left Jacobian of SO(3), shape (..., 3, 3)."""
    theta2 = np.sum(w * w, axis=-1)
    small = theta2 < 1e-10
    theta = np.sqrt(np.where(small, 1.0, theta2))
    half = 0.5 * theta
    # 1/t^2 - (1 + cos t) / (2 t sin t), series 1/12 + t^2/720 near 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(small, 1.0 / 12.0 + theta2 / 720.0, (1.0 - half / np.tan(half)) / (theta * theta))
    W = hat(w)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Poses (..., 4, 4) from tangent vectors (..., 6) ordered [omega (rad), v (m)], as GTSAM's Pose3.Expmap."""
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape == (6,):  # one tangent vector: a compiled pass
        return _exp_one(xi)
    w, v = xi[..., :3], xi[..., 3:]
    return make_pose(so3_exp(w), np.einsum("...ij,...j->...i", _v_matrix(w), v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vectors (..., 6) ordered [omega (rad), v (m)] from poses (..., 4, 4), as GTSAM's Pose3.Logmap."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    v = np.einsum("...ij,...j->...i", _v_inverse(w), T[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint matrices (..., 6, 6) for tangent order [omega, v]: Ad_T xi = Log(T Exp(xi) T^-1)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., 3:, :3] = hat(t) @ R
    return Ad


def relative_poses(T: np.ndarray, step: int = 1) -> np.ndarray:
    """Relative poses T_i^-1 T_{i+step} (N-step, 4, 4) along a pose sequence (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return se3_inverse(T[:-step]) @ T[step:]
