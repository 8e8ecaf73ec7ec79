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


def se3_jacobians_inverse_series_into(xi: np.ndarray, out: np.ndarray, out_left: np.ndarray) -> None:
    """Jr^-1(xi) into out and Jl^-1(xi) = Jr^-1(xi) - ad(xi) into out_left (E, 6, 6) for tangent vectors xi (E, 6)
    [omega (rad), v (m)] with rotation angles below 0.1 rad: the Bernoulli series of
    `vslam.geometry.jacobians.se3_right_jacobian_inverse` (I + ad/2 + ad^2/12 - ad^4/720 + ad^6/30240, the same
    truncation) evaluated entry by entry without a 6x6 product. ad^n = [[W^n, 0], [C_n, W^n]] (W = [w]x, V = [v]x,
    C_n = Σ_k W^k V W^(n-1-k)), and W^3 = -t^2 W with W V W = -(w.v) W give W^4 = -t^2 W^2, W^6 = t^4 W^2,
    C_2 = VW + WV = v w^T + w v^T - 2 (w.v) I, C_4 = -t^2 C_2 - 2 (w.v) W^2, C_6 = t^4 C_2 + 4 t^2 (w.v) W^2, so
    Jr^-1 = [[I + W/2 + a W^2, 0], [V/2 + a C_2 + b (w.v) W^2, I + W/2 + a W^2]] with a = 1/12 + t^2/720 + t^4/30240,
    b = 1/360 + t^2/7560 (W^2 = w w^T - t^2 I), and Jl^-1 the same with -W/2, -V/2: a symmetric part and a skew
    one, computed on (E,) rows (contiguous, fast numpy loops) and transposed into place once each."""
    E = len(xi)
    cols = np.ascontiguousarray(xi.T)  # (6, E)
    w, v = cols[:3], cols[3:]
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    wv = w[0] * v[0] + w[1] * v[1] + w[2] * v[2]
    a = 1.0 / 12.0 + theta2 * (1.0 / 720.0 + theta2 * (1.0 / 30240.0))
    b = wv * (1.0 / 360.0 + theta2 * (1.0 / 7560.0))
    sym = np.zeros((6, 6, E))
    skew = np.zeros((6, 6, E))
    diag_a = 1.0 - a * theta2
    diag_b = -(2.0 * a * wv + b * theta2)
    for r in range(3):
        for c in range(r, 3):
            ww = w[r] * w[c]
            A = a * ww
            B = a * (v[r] * w[c] + w[r] * v[c]) + b * ww
            if r == c:
                A += diag_a
                B += diag_b
            sym[r, c] = sym[c, r] = sym[r + 3, c + 3] = sym[c + 3, r + 3] = A
            sym[r + 3, c] = sym[c + 3, r] = B
    # Skew parts: W/2 in both diagonal blocks, V/2 in the lower-left one ([u]x: (0,1) = -u2, (0,2) = u1, (1,2) = -u0).
    for r, c, k in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
        sign = -0.5 if (r, c) != (0, 2) else 0.5
        hw, hv = sign * w[k], sign * v[k]
        skew[r, c] = skew[r + 3, c + 3] = hw
        skew[c, r] = skew[c + 3, r + 3] = -hw
        skew[r + 3, c] = hv
        skew[c + 3, r] = -hv
    out[...] = np.add(sym, skew, out=sym if out_left is None else None).transpose(2, 0, 1)
    if out_left is not None:
        out_left[...] = np.subtract(sym, skew, out=sym).transpose(2, 0, 1)
