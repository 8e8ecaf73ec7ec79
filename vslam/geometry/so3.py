"""SO(3): hat, exponential and logarithm maps, quaternions; every function is batched over leading axes."""

from __future__ import annotations

import numpy as np

_SMALL = 1e-10


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [w]x of shape (..., 3, 3) from vectors (..., 3)."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) in radians (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta2 < _SMALL
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    W = hat(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) in radians from rotation matrices (..., 3, 3); stable near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos_t = np.clip((tr - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos_t)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    sin_t = np.sin(theta)
    small = theta < 1e-5
    near_pi = np.pi - theta < 1e-3
    regular = ~(small | near_pi)
    scale = np.where(regular, theta / np.where(regular, 2.0 * sin_t, 1.0), 0.5 + theta * theta / 12.0)
    out = scale[..., None] * vee
    if np.any(near_pi):
        out[near_pi] = _log_near_pi(R[near_pi], theta[near_pi])
    return out


def _log_near_pi(R: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotation vectors for rotations within 1e-3 rad of pi, from the symmetric part of R."""
    # R + R^T = 2 cos(t) I + 2 (1 - cos t) a a^T: take the best-conditioned column.
    S = (R + np.swapaxes(R, -1, -2)) * 0.5
    cos_t = np.cos(theta)
    A = (S - cos_t[:, None, None] * np.eye(3)) / (1.0 - cos_t)[:, None, None]
    diag = np.diagonal(A, axis1=-2, axis2=-1)
    k = np.argmax(diag, axis=-1)
    idx = np.arange(len(R))
    axis = A[idx, :, k] / np.sqrt(np.maximum(diag[idx, k], 1e-300))[:, None]
    vee = np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1
    )
    sign = np.where(np.sum(vee * axis, axis=-1) < 0, -1.0, 1.0)
    return axis * (sign * theta)[:, None]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angles (...) in radians of rotation matrices (..., 3, 3), as arccos((tr R - 1) / 2)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return np.arccos(np.clip((tr - 1.0) * 0.5, -1.0, 1.0))


def quat_to_rotmat(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in [qx, qy, qz, qw] order (TUM); normalised first."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in [qx, qy, qz, qw] order with qw >= 0 from rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Shepperd's method: pick the largest of 4 candidates for numerical stability.
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2.0
    q = np.empty(R.shape[:-2] + (4,))
    r21_12 = R[..., 2, 1] - R[..., 1, 2]
    r02_20 = R[..., 0, 2] - R[..., 2, 0]
    r10_01 = R[..., 1, 0] - R[..., 0, 1]
    r01p10 = R[..., 0, 1] + R[..., 1, 0]
    r02p20 = R[..., 0, 2] + R[..., 2, 0]
    r12p21 = R[..., 1, 2] + R[..., 2, 1]
    w = np.select([k == 0, k == 1, k == 2, k == 3], [0.25 * s, r21_12 / s, r02_20 / s, r10_01 / s])
    x = np.select([k == 0, k == 1, k == 2, k == 3], [r21_12 / s, 0.25 * s, r01p10 / s, r02p20 / s])
    y = np.select([k == 0, k == 1, k == 2, k == 3], [r02_20 / s, r01p10 / s, 0.25 * s, r12p21 / s])
    z = np.select([k == 0, k == 1, k == 2, k == 3], [r10_01 / s, r02p20 / s, r12p21 / s, 0.25 * s])
    q[..., 0], q[..., 1], q[..., 2], q[..., 3] = x, y, z, w
    q *= np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (..., 3, 3) in the Frobenius norm to arbitrary 3x3 matrices (SVD)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt
