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


# Flat positions in a 6x6 matrix, and source components in xi = [omega, v], of ad(xi) = [[W, 0], [V, W]]
# (W = [omega]x, V = [v]x): ad_flat = xi @ _AD_BASIS, a product instead of 18 slice writes.
_AD_BASIS = np.zeros((6, 36))
for _r, _c, _sign, _comp in ((0, 1, -1, 2), (0, 2, 1, 1), (1, 0, 1, 2), (1, 2, -1, 0), (2, 0, -1, 1), (2, 1, 1, 0)):
    _AD_BASIS[_comp, _r * 6 + _c] = _sign  # W, top-left
    _AD_BASIS[_comp, (_r + 3) * 6 + _c + 3] = _sign  # W, bottom-right
    _AD_BASIS[_comp + 3, (_r + 3) * 6 + _c] = _sign  # V, bottom-left
# Below this rotation angle (rad) the Bernoulli series of Jr^-1 up to ad^6 is used (see se3_right_jacobian_inverse).
_SERIES_MAX_ANGLE = 0.1


def se3_ad(xi: np.ndarray) -> np.ndarray:
    """Adjoint ad(xi) = [[W, 0], [V, W]] of the se(3) Lie algebra, (E, 6, 6), for tangent vectors (E, 6)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(-1, 6)
    # A stack of (1, 6) @ (6, 36) products, not one (E, 6) @ (6, 36) BLAS call: numpy's multi-threaded OpenBLAS
    # spins its threads on a loaded 2-core machine and that single call then takes 4-6 ms instead of 0.1-0.3 ms.
    return (xi[:, None, :] @ _AD_BASIS).reshape(-1, 6, 6)


def se3_right_jacobian_inverse(xi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SE(3), shape (..., 6, 6), for tangent vectors (..., 6) ordered [omega, v].

    Rotation angles below 0.1 rad (almost every edge of a pose graph near its optimum) use the Bernoulli series
    Jr^-1 = I + ad/2 + ad^2/12 - ad^4/720 + ad^6/30240 (two or three batched 6x6 products, half the time of the
    closed form: 1.7 vs 3.4 ms for 6275 edges). ad's eigenvalues are 0 and ±i theta, so the first omitted term,
    8 (1/1209600) theta^7 |v| in the lower-left block (derivative of theta^8 in the direction of v), is ~3e-12
    relative to the leading |v|/2 at theta = 0.1 and falls as theta^7; the closed form loses more than that to cancellation below ~0.01 rad (measured against a 30-term
    long-double series: 3e-9 at theta = 1e-3, the series 2e-15). Larger angles: the closed form.
    """
    xi = np.asarray(xi, dtype=np.float64)
    shape = xi.shape[:-1]
    flat = xi.reshape(-1, 6)
    work = np.empty((4, len(flat), 6, 6))
    return se3_right_jacobian_inverse_into(flat, *work).reshape(shape + (6, 6))


def se3_right_jacobian_inverse_into(
    xi: np.ndarray, ad: np.ndarray, ad2: np.ndarray, work: np.ndarray, out: np.ndarray,
    out_left: np.ndarray | None = None,
) -> np.ndarray:
    """`se3_right_jacobian_inverse` of xi (E, 6) written into out (E, 6, 6), with work arrays ad, ad2, work
    (ad contiguous; out and work may be strided views). With out_left (E, 6, 6), also the inverse LEFT Jacobian
    Jl^-1(xi) = Jr^-1(-xi) = Jr^-1(xi) - ad(xi) (one subtraction).

    When every series angle is below 0.01 rad the ad^6 term is left out too: its own size, 6 (1/30240) theta^5 |v|,
    is then < 1e-13 relative, and the batch needs one 6x6 product less. When more than half the angles are above
    0.1 rad, the closed form is used for the whole batch (the series would be thrown away for most of it).
    """
    E = len(xi)
    theta2 = np.einsum("ij,ij->i", xi[:, :3], xi[:, :3])
    large = theta2 >= _SERIES_MAX_ANGLE**2
    num_large = int(np.count_nonzero(large))
    np.matmul(xi[:, None, :], _AD_BASIS, out=ad.reshape(E, 1, 36))  # stacked: see se3_ad
    if 2 * num_large > E:
        # Mostly large angles (a graph far from its optimum, or smallGrid3D's): the closed form for all.
        out[...] = se3_right_jacobian_inverse_closed_form(xi)
    else:
        max_series_theta2 = float(np.max(theta2, initial=0.0, where=~large))
        np.matmul(ad, ad, out=ad2)
        # Horner: I + ad/2 + ad2 (I/12 + ad2 (-I/720 + ad2/30240)); `out` may be strided: diagonals via einsum.
        diag_out, diag_work = np.einsum("eii->ei", out), np.einsum("eii->ei", work)
        if max_series_theta2 < 1e-4:
            np.multiply(ad2, -1.0 / 720.0, out=work)
        else:
            np.multiply(ad2, 1.0 / 30240.0, out=out)
            diag_out -= 1.0 / 720.0
            np.matmul(ad2, out, out=work)
        diag_work += 1.0 / 12.0
        np.matmul(ad2, work, out=out)
        out += np.multiply(ad, 0.5, out=ad2)  # ad2 is free now; ad itself stays for Jl^-1
        diag_out += 1.0
        if num_large:
            out[large] = se3_right_jacobian_inverse_closed_form(xi[large])
    if out_left is not None:
        # f(x) = x / (1 - e^-x) gives Jr^-1 = f(ad), Jl^-1 = f(-ad), and f(x) - f(-x) = x exactly: Jl^-1 = Jr^-1 - ad.
        np.subtract(out, ad, out=out_left)
    return out


def se3_right_jacobian_inverse_closed_form(xi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SE(3) by its closed form, shape (..., 6, 6), for tangent vectors (..., 6)."""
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
