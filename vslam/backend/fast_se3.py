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


_SERIES_MAX_THETA2 = 0.01  # (0.1 rad)^2: below, a(s) and a'(s) by their series (`se3_jacobians_inverse_into`)


def se3_jacobians_inverse_into(
    xi: np.ndarray, out: np.ndarray, out_left: np.ndarray | None = None, work: np.ndarray | None = None
) -> None:
    """Inverse right Jacobians Jr^-1(xi) into out and inverse left ones Jl^-1(xi) = Jr^-1(-xi) into out_left
    (E, 6, 6), for tangent vectors xi (E, 6) [omega (rad), v (m)] with rotation angles t < 2 pi, entry by entry and
    without a 6x6 product.

    Jr^-1 = f(ad), f(x) = x / (1 - e^-x) = 1 + x/2 + Σ_m c_m x^(2m), c_m = B_2m / (2m)!. With W = [w]x, V = [v]x,
    ad^n = [[W^n, 0], [C_n, W^n]], C_n = Σ_k W^k V W^(n-1-k); W^3 = -t^2 W and W V W = -(w.v) W give
    W^2m = (-s)^(m-1) W^2 and C_2m = (-s)^(m-1) C_2 - 2 (m-1) (w.v) (-s)^(m-2) W^2 (s = t^2), so
        Jr^-1 = [[I + W/2 + a W^2, 0], [V/2 + a C_2 + 2 a'(s) (w.v) W^2, I + W/2 + a W^2]],
    W^2 = w w^T - s I, C_2 = v w^T + w v^T - 2 (w.v) I, a(s) = Σ c_m (-s)^(m-1) = (1 - (t/2) cot(t/2)) / s (the
    SO(3) coefficient) and a'(s) = -1/t^4 + csc^2(t/2) / (8 t^2) + cot(t/2) / (4 t^3); below 0.1 rad their series
    (1/12 + s/720 + s^2/30240 + s^3/1209600 and its derivative: the next terms are below 1e-17 relative).
    Jl^-1 = Jr^-1 - ad: the same symmetric part with the skew one (W/2, V/2) negated. Computed on (E,) rows
    (contiguous numpy loops), transposed into place once: parking-garage's 1024-edge chunk 0.42 ms against 1.2 ms
    for the geometry module's series of 6x6 products, smallGrid3D's 297 large-angle edges ~0.15 vs 0.52 ms for its
    closed form (which also loses ~3e-9 to cancellation at 1e-3 rad, this one nowhere). work: optional (2, 6, 6, E)
    scratch (contents overwritten), not overlapping xi or the outputs."""
    E = len(xi)
    cols = np.ascontiguousarray(xi.T)  # (6, E)
    w, v = cols[:3], cols[3:]
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    wv = w[0] * v[0] + w[1] * v[1] + w[2] * v[2]
    a = 1.0 / 12.0 + theta2 * (1.0 / 720.0 + theta2 * (1.0 / 30240.0 + theta2 * (1.0 / 1209600.0)))
    da = 1.0 / 720.0 + theta2 * (2.0 / 30240.0 + theta2 * (3.0 / 1209600.0))
    large = theta2 >= _SERIES_MAX_THETA2
    if large.any():
        t2 = theta2[large]
        t = np.sqrt(t2)
        cot = 1.0 / np.tan(0.5 * t)
        a[large] = (1.0 - 0.5 * t * cot) / t2
        da[large] = -1.0 / (t2 * t2) + (1.0 + cot * cot) / (8.0 * t2) + cot / (4.0 * t2 * t)
    b = 2.0 * da * wv
    if work is None:
        work = np.empty((2, 6, 6, E))
    sym, skew = work[0], work[1]
    sym[:3, 3:] = 0.0  # the only block of sym the loop below does not write
    skew.fill(0.0)  # its diagonals and upper-right block stay zero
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
