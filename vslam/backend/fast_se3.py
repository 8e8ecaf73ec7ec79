"""SE(3) exp and log on stacks of 4x4 poses, written with cross products on (N, 3) rows instead of batched 3x3
matrices: the same numbers as `vslam.geometry.se3` (same branches and thresholds), several times fewer numpy
passes, which is what the per-iteration cost of a pose graph (thousands of small poses) is made of."""

from __future__ import annotations

import numpy as np

from vslam.geometry.so3 import so3_log


def se3_log_fast(T: np.ndarray) -> np.ndarray:
    """Tangent vectors (E, 6) [omega, v] of poses (E, 4, 4), equal to `se3_log` (same SO(3) log, V^-1 t by cross
    products instead of 3x3 matrices: V^-1 t = t - (w x t)/2 + d w x (w x t), d = 1/t^2 - (1+cos t)/(2 t sin t))."""
    w = so3_log(T[:, :3, :3])
    t = T[:, :3, 3]
    theta2 = np.einsum("ij,ij->i", w, w)
    small = theta2 < 1e-10  # the threshold of se3._v_inverse, so both give the same numbers
    theta = np.sqrt(np.where(small, 1.0, theta2))
    half = 0.5 * theta
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(small, 1.0 / 12.0 + theta2 / 720.0, (1.0 - half / np.tan(half)) / (theta * theta))
    wt = _cross(w, t)
    out = np.empty((len(T), 6))
    out[:, :3] = w
    out[:, 3:] = t - 0.5 * wt + d[:, None] * _cross(w, wt)
    return out


def se3_exp_fast(xi: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) from tangent vectors (N, 6) [omega (rad), v (m)], equal to `se3_exp`: Rodrigues
    R = I + a [w]x + b [w]x^2 with [w]x^2 = w w^T - |w|^2 I, and t = V v = v + b (w x v) + c w x (w x v)."""
    w, v = xi[:, :3], xi[:, 3:]
    theta2 = np.einsum("ij,ij->i", w, w)
    small = theta2 < 1e-10  # the thresholds of so3_exp and se3._v_matrix
    theta = np.sqrt(np.where(small, 1.0, theta2))
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(theta) / theta)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (theta * theta))
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - np.sin(theta)) / (theta * theta * theta))
    T = np.zeros((len(xi), 4, 4))
    R = T[:, :3, :3]
    np.multiply(b[:, None, None] * w[:, :, None], w[:, None, :], out=R)  # b w w^T
    diag = np.einsum("nii->ni", R)
    diag += (1.0 - b * theta2)[:, None]
    aw = a[:, None] * w
    R[:, 0, 1] -= aw[:, 2]
    R[:, 0, 2] += aw[:, 1]
    R[:, 1, 0] += aw[:, 2]
    R[:, 1, 2] -= aw[:, 0]
    R[:, 2, 0] -= aw[:, 1]
    R[:, 2, 1] += aw[:, 0]
    wv = _cross(w, v)
    T[:, :3, 3] = v + b[:, None] * wv + c[:, None] * _cross(w, wv)
    T[:, 3, 3] = 1.0
    return T


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products (E, 3) (np.cross is several times slower on small rows)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


# hat(u) = u @ _HAT_BASIS reshaped (3, 3): a stacked (1, 3) @ (3, 9) product instead of six slice writes.
_HAT_BASIS = np.zeros((3, 9))
for _r, _c, _sign, _comp in ((0, 1, -1, 2), (0, 2, 1, 1), (1, 0, 1, 2), (1, 2, -1, 0), (2, 0, -1, 1), (2, 1, 1, 0)):
    _HAT_BASIS[_comp, _r * 3 + _c] = _sign


def se3_right_jacobian_inverse_closed_fast(xi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobians (E, 6, 6) of SE(3) tangent vectors xi (E, 6) [omega (rad), v (m)] by the closed
    form, equal to `vslam.geometry.jacobians.se3_right_jacobian_inverse_closed_form` (same formulas and
    series thresholds) in about a third of the numpy calls: Jr^-1(xi) = [[A, 0], [-A Q A, A]] with w = -omega,
    v = -v, A = (1 - d t^2) I + d w w^T - [w]x / 2 and Barfoot's Q expanded into
    Q = q0 I + c1 (v w^T + w v^T) - 2 c3 (w.v) w w^T + [0.5 v + (c2 - c1)(w.v) w + c2 w x (w x v)]x,
    q0 = 2 (w.v)(c3 t^2 - c1). Used for batches of mostly large angles (smallGrid3D's edges)."""
    E = len(xi)
    w, v = -xi[:, :3], -xi[:, 3:]
    theta2 = np.einsum("ij,ij->i", w, w)
    tiny = theta2 < 1e-10  # so3 coefficients' threshold (d)
    small = theta2 < 1e-6  # Q's threshold
    theta = np.sqrt(np.where(tiny, 1.0, theta2))
    ts = np.sqrt(np.where(small, 1.0, theta2))
    s, c = np.sin(ts), np.cos(ts)
    t2 = ts * ts
    with np.errstate(divide="ignore", invalid="ignore"):
        half = 0.5 * theta
        d = np.where(tiny, 1.0 / 12.0 + theta2 / 720.0, (1.0 - half / np.tan(half)) / (theta * theta))
    c1 = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (ts - s) / (t2 * ts))
    c2 = np.where(small, 1.0 / 24.0 - theta2 / 720.0, (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2))
    c3 = np.where(small, 1.0 / 120.0 - theta2 / 2520.0, (2.0 * ts - 3.0 * s + ts * c) / (2.0 * t2 * t2 * ts))
    wv = np.einsum("ij,ij->i", w, v)
    ww = w[:, :, None] * w[:, None, :]
    vw = v[:, :, None] * w[:, None, :]
    u = 0.5 * v + ((c2 - c1) * wv)[:, None] * w + c2[:, None] * _cross(w, _cross(w, v))
    # Hats of -w/2 (for A) and u (for Q) in one stacked product.
    hats = (np.stack([-0.5 * w, u], axis=1) @ _HAT_BASIS).reshape(E, 2, 3, 3)
    A = d[:, None, None] * ww + hats[:, 0]
    diag = np.einsum("nii->ni", A)
    diag += (1.0 - d * theta2)[:, None]
    Q = c1[:, None, None] * (vw + np.swapaxes(vw, 1, 2)) - (2.0 * c3 * wv)[:, None, None] * ww + hats[:, 1]
    diag = np.einsum("nii->ni", Q)
    diag += (2.0 * wv * (c3 * theta2 - c1))[:, None]
    out = np.zeros((E, 6, 6))
    out[:, :3, :3] = A
    out[:, 3:, 3:] = A
    np.matmul(A, Q, out=out[:, 3:, :3])
    out[:, 3:, :3] = -(out[:, 3:, :3] @ A)
    return out
