"""SE(2) on 3x3 homogeneous matrices, batched over leading axes; tangent order [vx, vy, theta] as GTSAM's Pose2.

Right perturbation X ⊞ d = X @ Exp(d), the same convention as SE(3) in `vslam.geometry.se3`
(the only difference: GTSAM's Pose2 puts the rotation LAST in its tangent vector, so we do too).
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-10


def rot2(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 2, 2) from angles (...) in radians."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    R = np.empty(theta.shape + (2, 2))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


def make_pose2(x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """3x3 poses (..., 3, 3) from positions x, y (m) and headings theta (rad), as GTSAM's Pose2(x, y, theta)."""
    x, y, theta = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (x, y, theta)))
    T = np.zeros(x.shape + (3, 3))
    T[..., :2, :2] = rot2(theta)
    T[..., 0, 2] = x
    T[..., 1, 2] = y
    T[..., 2, 2] = 1.0
    return T


def pose2_to_xytheta(T: np.ndarray) -> np.ndarray:
    """[x (m), y (m), theta (rad)] (..., 3) of 3x3 poses (..., 3, 3); theta in (-pi, pi]."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 2], T[..., 1, 2], np.arctan2(T[..., 1, 0], T[..., 0, 0])], axis=-1)


def se2_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse poses (..., 3, 3) using the rigid structure (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :2, :2], -1, -2)
    out = np.zeros(T.shape)
    out[..., :2, :2] = Rt
    out[..., :2, 2] = -np.einsum("...ij,...j->...i", Rt, T[..., :2, 2])
    out[..., 2, 2] = 1.0
    return out


def _sinc_terms(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """a = sin(t)/t and b = (1 - cos t)/t, with their series near t = 0."""
    t2 = theta * theta
    small = t2 < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, theta * (0.5 - t2 / 24.0), (1.0 - np.cos(safe)) / safe)
    return a, b


def se2_exp(xi: np.ndarray) -> np.ndarray:
    """Poses (..., 3, 3) from tangent vectors (..., 3) [vx, vy, theta], as GTSAM's Pose2.Expmap."""
    xi = np.asarray(xi, dtype=np.float64)
    v, theta = xi[..., :2], xi[..., 2]
    a, b = _sinc_terms(theta)
    # t = V v with V = [[a, -b], [b, a]].
    x = a * v[..., 0] - b * v[..., 1]
    y = b * v[..., 0] + a * v[..., 1]
    return make_pose2(x, y, theta)


def se2_log(T: np.ndarray) -> np.ndarray:
    """Tangent vectors (..., 3) [vx, vy, theta] of poses (..., 3, 3), as GTSAM's Pose2.Logmap."""
    T = np.asarray(T, dtype=np.float64)
    theta = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    a, b = _sinc_terms(theta)
    det = a * a + b * b
    tx, ty = T[..., 0, 2], T[..., 1, 2]
    # V^-1 = [[a, b], [-b, a]] / (a^2 + b^2).
    vx = (a * tx + b * ty) / det
    vy = (-b * tx + a * ty) / det
    return np.stack([vx, vy, theta], axis=-1)


def se2_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint matrices (..., 3, 3) for tangent order [vx, vy, theta]: Ad_T xi = Log(T Exp(xi) T^-1)."""
    T = np.asarray(T, dtype=np.float64)
    Ad = np.zeros(T.shape)
    Ad[..., :2, :2] = T[..., :2, :2]
    Ad[..., 0, 2] = T[..., 1, 2]
    Ad[..., 1, 2] = -T[..., 0, 2]
    Ad[..., 2, 2] = 1.0
    return Ad
