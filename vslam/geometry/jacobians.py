"""Right Jacobians of SO(3), SE(3) and SE(2) and their inverses, batched over leading axes.

The right Jacobian Jr(xi) is defined by Exp(xi + d) ≈ Exp(xi) Exp(Jr(xi) d); its inverse gives
Log(Exp(xi) Exp(d)) ≈ xi + Jr^-1(xi) d, which is what a between-factor error needs.
Tangent orders: SO(3) [omega]; SE(3) [omega, v] (GTSAM Pose3); SE(2) [vx, vy, theta] (GTSAM Pose2).
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.so3 import hat

_SMALL = 1e-10


def _so3_coefficients(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """theta^2 and b = (1-cos t)/t^2, c = (t - sin t)/t^3, d = 1/t^2 - (1+cos t)/(2 t sin t), series near 0."""
    theta2 = np.sum(w * w, axis=-1)
    small = theta2 < _SMALL
    theta = np.sqrt(np.where(small, 1.0, theta2))
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (theta * theta))
        c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - np.sin(theta)) / (theta**3))
        half = 0.5 * theta
        d = np.where(small, 1.0 / 12.0 + theta2 / 720.0, (1.0 - half / np.tan(half)) / (theta * theta))
    return theta2, b, c, d


def so3_right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian Jr(w) = I - b [w]x + c [w]x^2 of SO(3), shape (..., 3, 3), w in radians."""
    w = np.asarray(w, dtype=np.float64)
    _, b, c, _ = _so3_coefficients(w)
    W = hat(w)
    return np.eye(3) - b[..., None, None] * W + c[..., None, None] * (W @ W)


def so3_right_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian Jr^-1(w) = I + [w]x / 2 + d [w]x^2 of SO(3), shape (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    _, _, _, d = _so3_coefficients(w)
    W = hat(w)
    return np.eye(3) + 0.5 * W + d[..., None, None] * (W @ W)


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Outer products a b^T, shape (..., 3, 3)."""
    return a[..., :, None] * b[..., None, :]


def _hat_squared(w: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """[w]x^2 = w w^T - |w|^2 I without a (slow, tiny) batched matmul."""
    return _outer(w, w) - theta2[..., None, None] * np.eye(3)


def _se3_q_matrix(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Barfoot's Q(rho=v, phi=w) block of the SE(3) left Jacobian, shape (..., 3, 3).

    Q = V/2 + c1 (PV + VP + PVP) + c2 (PPV + VPP - 3 PVP) + c3 (PVPP + PPVP) with P = [w]x, V = [v]x, expanded
    with [a]x[b]x = b a^T - (a.b) I and a b^T - b a^T = [b x a]x into outer products (no 3x3 matmuls):
    PVP = -(w.v) P, PPV + VPP - 3 PVP = [w x (w x v)]x + (w.v) P, PVPP = PPVP = -(w.v) PP.
    """
    theta2 = np.sum(w * w, axis=-1)
    small = theta2 < 1e-6
    theta = np.sqrt(np.where(small, 1.0, theta2))
    s, c = np.sin(theta), np.cos(theta)
    t2 = theta * theta  # equals theta2 except where small, where it is 1 (keeps the unused branch finite)
    c1 = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - s) / theta**3)
    c2 = np.where(small, 1.0 / 24.0 - theta2 / 720.0, (t2 + 2.0 * c - 2.0) / (2.0 * t2 * t2))
    c3 = np.where(small, 1.0 / 120.0 - theta2 / 2520.0, (2.0 * theta - 3.0 * s + theta * c) / (2.0 * theta**5))
    wv = np.sum(w * v, axis=-1)
    P = hat(w)
    wwv = np.cross(w, np.cross(w, v))
    X = lambda a: a[..., None, None]  # noqa: E731 - broadcast per-batch scalars over 3x3
    return (
        0.5 * hat(v)
        + X(c1) * (_outer(v, w) + _outer(w, v) - X(2.0 * wv) * np.eye(3) - X(wv) * P)
        + X(c2) * (hat(wwv) + X(wv) * P)
        - X(2.0 * c3 * wv) * _hat_squared(w, theta2)
    )


def se3_right_jacobian_inverse(xi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SE(3), shape (..., 6, 6), for tangent vectors (..., 6) ordered [omega, v]."""
    xi = np.asarray(xi, dtype=np.float64)
    # Jr(xi) = Jl(-xi); Jl = [[J, 0], [Q, J]] in [omega, v] order, so Jl^-1 = [[Ji, 0], [-Ji Q Ji, Ji]].
    w, v = -xi[..., :3], -xi[..., 3:]
    theta2, _, _, d = _so3_coefficients(w)
    Ji = np.eye(3) - 0.5 * hat(w) + d[..., None, None] * _hat_squared(w, theta2)
    Q = _se3_q_matrix(v, w)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = Ji
    out[..., 3:, 3:] = Ji
    out[..., 3:, :3] = -Ji @ Q @ Ji
    return out


def se3_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SE(3), shape (..., 6, 6), for tangent vectors (..., 6) ordered [omega, v]."""
    xi = np.asarray(xi, dtype=np.float64)
    w, v = -xi[..., :3], -xi[..., 3:]
    J = so3_right_jacobian(-w)  # Jl(w) = Jr(-w)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., 3:, :3] = _se3_q_matrix(v, w)
    return out


def _se2_blocks(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a = sin t / t, b = (1 - cos t)/t and the third column (2,) of the SE(2) right Jacobian."""
    rho1, rho2, theta = xi[..., 0], xi[..., 1], xi[..., 2]
    t2 = theta * theta
    small = t2 < 1e-8
    safe = np.where(small, 1.0, theta)
    s, c = np.sin(safe), np.cos(safe)
    a = np.where(small, 1.0 - t2 / 6.0, s / safe)
    b = np.where(small, theta * (0.5 - t2 / 24.0), (1.0 - c) / safe)
    b2 = np.where(small, 0.5 - t2 / 24.0, (1.0 - c) / (safe * safe))  # (1 - cos t)/t^2
    c2 = np.where(small, theta * (1.0 / 6.0 - t2 / 120.0), (safe - s) / (safe * safe))  # (t - sin t)/t^2
    col = np.stack([rho1 * c2 - rho2 * b2, rho1 * b2 + rho2 * c2], axis=-1)
    return a, b, col


def se2_right_jacobian(xi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SE(2), shape (..., 3, 3), for tangent vectors (..., 3) [vx, vy, theta] (Sola et al. 2018)."""
    xi = np.asarray(xi, dtype=np.float64)
    a, b, col = _se2_blocks(xi)
    J = np.zeros(xi.shape[:-1] + (3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = a, b, -b, a
    J[..., :2, 2] = col
    J[..., 2, 2] = 1.0
    return J


def se2_right_jacobian_inverse(xi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SE(2), shape (..., 3, 3), for tangent vectors (..., 3) [vx, vy, theta]."""
    xi = np.asarray(xi, dtype=np.float64)
    a, b, col = _se2_blocks(xi)
    det = a * a + b * b
    # A = [[a, b], [-b, a]] is a scaled rotation, A^-1 = [[a, -b], [b, a]] / det.
    ia, ib = a / det, b / det
    J = np.zeros(xi.shape[:-1] + (3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = ia, -ib, ib, ia
    J[..., 0, 2] = -(ia * col[..., 0] - ib * col[..., 1])
    J[..., 1, 2] = -(ib * col[..., 0] + ia * col[..., 1])
    J[..., 2, 2] = 1.0
    return J
