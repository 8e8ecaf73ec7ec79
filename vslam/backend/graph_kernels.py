"""The pose graph's compiled passes (numba): errors and squared whitened errors, every edge's
normal-equation rows added straight into the sparse assembly buffer, and the retraction, for SE(3) and SE(2).

The same formulas as the numpy rows of `edge_blocks` (`EdgeBlocks.squared_errors`, `EdgeBlocks.blocks` +
`NormalEquations.assemble_edge_blocks`) and `Group.retract`, which stay their tested reference; sums run in another
order, so results agree to rounding. One pass per edge keeps everything in registers and the L1 cache, where the
numpy rows take ~60 batched calls over (E, 6, 6) stacks per linearisation (numpy's per-call and per-matrix
overhead, not the flops, made up most of a linearisation).

Conventions as everywhere in the back-end: e = Log(Z^-1 X_i^-1 X_j), right perturbations X Exp(d), tangent order
[omega, v] for SE(3) and [vx, vy, theta] for SE(2); Ω = R^T R with R upper triangular (`information.sqrt_information`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_SERIES_MAX_THETA2 = 0.01  # as fast_se3: a(s), a'(s) by their series below 0.1 rad


@numba.njit(cache=True, nogil=True, inline="always")
def _so3_log(m: np.ndarray, w: np.ndarray) -> None:
    """Rotation vector w (3,) of the rotation in m[:3, :3], as geometry.so3.so3_log (same branches)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cos_t = min(max((tr - 1.0) * 0.5, -1.0), 1.0)
    theta = math.acos(cos_t)
    v0, v1, v2 = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    if math.pi - theta < 1e-3:
        # Near pi: the axis from the symmetric part, the best-conditioned column, signed by the skew part.
        c = math.cos(theta)
        inv = 1.0 / (1.0 - c)
        k = 0
        best = -1e300
        for d in range(3):
            val = (m[d, d] - c) * inv
            if val > best:
                best, k = val, d
        norm = 1.0 / math.sqrt(max(best, 1e-300))
        a0 = (0.5 * (m[0, k] + m[k, 0]) - (c if k == 0 else 0.0)) * inv * norm
        a1 = (0.5 * (m[1, k] + m[k, 1]) - (c if k == 1 else 0.0)) * inv * norm
        a2 = (0.5 * (m[2, k] + m[k, 2]) - (c if k == 2 else 0.0)) * inv * norm
        sign = -1.0 if v0 * a0 + v1 * a1 + v2 * a2 < 0.0 else 1.0
        w[0], w[1], w[2] = a0 * sign * theta, a1 * sign * theta, a2 * sign * theta
        return
    if theta < 1e-5:
        scale = 0.5 + theta * theta / 12.0
    else:
        scale = theta / (2.0 * math.sin(theta))
    w[0], w[1], w[2] = scale * v0, scale * v1, scale * v2


@numba.njit(cache=True, nogil=True, inline="always")
def _se3_error(
    poses: np.ndarray, a: int, b: int, Zinv: np.ndarray, d: np.ndarray, m: np.ndarray, e: np.ndarray
) -> None:
    """e (6,) = Log(Z^-1 X_a^-1 X_b) (se3_log_fast's formulas), using d, m (3, 4) as work space."""
    # D = X_a^-1 X_b = [R_a^T R_b, R_a^T (t_b - t_a)] into d, then M = Z^-1 D into m.
    for r in range(3):
        for c in range(3):
            d[r, c] = (poses[a, 0, r] * poses[b, 0, c] + poses[a, 1, r] * poses[b, 1, c]
                       + poses[a, 2, r] * poses[b, 2, c])
        d[r, 3] = (poses[a, 0, r] * (poses[b, 0, 3] - poses[a, 0, 3])
                   + poses[a, 1, r] * (poses[b, 1, 3] - poses[a, 1, 3])
                   + poses[a, 2, r] * (poses[b, 2, 3] - poses[a, 2, 3]))
    for r in range(3):
        for c in range(4):
            m[r, c] = Zinv[r, 0] * d[0, c] + Zinv[r, 1] * d[1, c] + Zinv[r, 2] * d[2, c]
        m[r, 3] += Zinv[r, 3]
    _so3_log(m, e)
    w0, w1, w2 = e[0], e[1], e[2]
    t0, t1, t2 = m[0, 3], m[1, 3], m[2, 3]
    theta2 = w0 * w0 + w1 * w1 + w2 * w2
    if theta2 < 1e-10:
        dd = 1.0 / 12.0 + theta2 / 720.0
    else:
        theta = math.sqrt(theta2)
        half = 0.5 * theta
        dd = (1.0 - half / math.tan(half)) / theta2
    # V^-1 t = t - (w x t) / 2 + d w x (w x t)
    c0, c1, c2 = w1 * t2 - w2 * t1, w2 * t0 - w0 * t2, w0 * t1 - w1 * t0
    e[3] = t0 - 0.5 * c0 + dd * (w1 * c2 - w2 * c1)
    e[4] = t1 - 0.5 * c1 + dd * (w2 * c0 - w0 * c2)
    e[5] = t2 - 0.5 * c2 + dd * (w0 * c1 - w1 * c0)


@numba.njit(cache=True, nogil=True, inline="always")
def _se2_error(poses: np.ndarray, a: int, b: int, Zinv: np.ndarray, e: np.ndarray) -> None:
    """e (3,) = Log(Z^-1 X_a^-1 X_b) [vx, vy, theta] (geometry.se2's formulas)."""
    # D = X_a^-1 X_b
    ca, sa = poses[a, 0, 0], poses[a, 1, 0]
    dx, dy = poses[b, 0, 2] - poses[a, 0, 2], poses[b, 1, 2] - poses[a, 1, 2]
    d00 = ca * poses[b, 0, 0] + sa * poses[b, 1, 0]
    d10 = -sa * poses[b, 0, 0] + ca * poses[b, 1, 0]
    tx, ty = ca * dx + sa * dy, -sa * dx + ca * dy
    # M = Z^-1 D (first column of the rotation and the translation are all Log needs)
    m00 = Zinv[0, 0] * d00 + Zinv[0, 1] * d10
    m10 = Zinv[1, 0] * d00 + Zinv[1, 1] * d10
    mx = Zinv[0, 0] * tx + Zinv[0, 1] * ty + Zinv[0, 2]
    my = Zinv[1, 0] * tx + Zinv[1, 1] * ty + Zinv[1, 2]
    theta = math.atan2(m10, m00)
    t2 = theta * theta
    if t2 < 1e-10:
        sa_, sb_ = 1.0 - t2 / 6.0, theta * (0.5 - t2 / 24.0)
    else:
        sa_, sb_ = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta
    det = sa_ * sa_ + sb_ * sb_
    e[0] = (sa_ * mx + sb_ * my) / det
    e[1] = (-sb_ * mx + sa_ * my) / det
    e[2] = theta


@numba.njit(cache=True, nogil=True, inline="always")
def _whitened_square(R: np.ndarray, e: np.ndarray, r: np.ndarray) -> float:
    """r = R e for upper-triangular R (k, k); returns |r|^2."""
    k = e.shape[0]
    s = 0.0
    for p in range(k):
        acc = 0.0
        for q in range(p, k):
            acc += R[p, q] * e[q]
        r[p] = acc
        s += acc * acc
    return s


@numba.njit(cache=True, nogil=True)
def se3_squared_errors(
    poses: np.ndarray, i: np.ndarray, j: np.ndarray, index: np.ndarray, Z_inv: np.ndarray, R: np.ndarray,
    e: np.ndarray, s: np.ndarray,
) -> None:
    """Errors e (E, 6) and squared whitened errors s (E,) = |R e|^2 of SE(3) edges (i, j) at poses (N, 4, 4);
    edge n's Z^-1 and R are Z_inv[index[n]], R[index[n]]."""
    d = np.empty((3, 4))
    m = np.empty((3, 4))
    r = np.empty(6)
    for n in range(i.shape[0]):
        g = index[n]
        _se3_error(poses, i[n], j[n], Z_inv[g], d, m, e[n])
        s[n] = _whitened_square(R[g], e[n], r)


@numba.njit(cache=True, nogil=True)
def se2_squared_errors(
    poses: np.ndarray, i: np.ndarray, j: np.ndarray, index: np.ndarray, Z_inv: np.ndarray, R: np.ndarray,
    e: np.ndarray, s: np.ndarray,
) -> None:
    """Errors e (E, 3) and squared whitened errors s (E,) = |R e|^2 of SE(2) edges (i, j) at poses (N, 3, 3);
    edge n's Z^-1 and R are Z_inv[index[n]], R[index[n]]."""
    r = np.empty(3)
    for n in range(i.shape[0]):
        g = index[n]
        _se2_error(poses, i[n], j[n], Z_inv[g], e[n])
        s[n] = _whitened_square(R[g], e[n], r)


@numba.njit(cache=True, nogil=True, inline="always")
def _add_rows(
    first: np.ndarray, second: np.ndarray, R: np.ndarray, e: np.ndarray, weight: float, target: np.ndarray,
    out: np.ndarray, A: np.ndarray, B: np.ndarray, r: np.ndarray, k: int,
) -> None:
    """Add one edge's k-rows to out (rows, k) at target (3k + 2,) (the layout of `EdgeBlocks.blocks`): with
    A = R first, B = R second, r = R e, times weight: the rows of B^T A and B^T B interleaved, r^T A, r^T B, the rows
    of A^T A. k: the tangent dimension, passed as a literal so that the compiler sees fixed loop bounds."""
    for p in range(k):
        for c in range(k):
            acc_a = 0.0
            acc_b = 0.0
            for q in range(p, k):
                acc_a += R[p, q] * first[q, c]
                acc_b += R[p, q] * second[q, c]
            A[p, c] = acc_a
            B[p, c] = acc_b
        acc = 0.0
        for q in range(p, k):
            acc += R[p, q] * e[q]
        r[p] = acc
    for p in range(k):
        row_ba, row_bb, row_aa = target[2 * p], target[2 * p + 1], target[2 * k + 2 + p]
        for c in range(k):
            ba = 0.0
            bb = 0.0
            aa = 0.0
            for q in range(k):
                ba += B[q, p] * A[q, c]
                bb += B[q, p] * B[q, c]
                aa += A[q, p] * A[q, c]
            out[row_ba, c] += weight * ba
            out[row_bb, c] += weight * bb
            out[row_aa, c] += weight * aa
    row_ga, row_gb = target[2 * k], target[2 * k + 1]
    for c in range(k):
        ga = 0.0
        gb = 0.0
        for q in range(k):
            ga += r[q] * A[q, c]
            gb += r[q] * B[q, c]
        out[row_ga, c] += weight * ga
        out[row_gb, c] += weight * gb


@numba.njit(cache=True, nogil=True)
def se3_add_edge_rows(
    e: np.ndarray, index: np.ndarray, R: np.ndarray, minus_ad_z_inv: np.ndarray, weights: np.ndarray,
    num_forward: int, target: np.ndarray, out: np.ndarray,
) -> None:
    """Add every SE(3) edge's normal-equation rows at errors e (E, 6) into out (rows, 6) at target (E, 20):
    Jj = Jr^-1(e), Ji = Jl^-1(e) (-Ad(Z^-1)) (`EdgeBlocks.blocks`), edges from num_forward on used reversed; edge
    n's R and -Ad(Z^-1) are R[index[n]], minus_ad_z_inv[index[n]], its weight weights[n]."""
    Jr = np.empty((6, 6))
    Ji = np.empty((6, 6))
    Jl = np.empty((6, 6))
    A = np.empty((6, 6))
    B = np.empty((6, 6))
    r = np.empty(6)
    for n in range(e.shape[0]):
        w0, w1, w2, v0, v1, v2 = e[n, 0], e[n, 1], e[n, 2], e[n, 3], e[n, 4], e[n, 5]
        theta2 = w0 * w0 + w1 * w1 + w2 * w2
        wv = w0 * v0 + w1 * v1 + w2 * v2
        if theta2 < _SERIES_MAX_THETA2:
            a = 1.0 / 12.0 + theta2 * (1.0 / 720.0 + theta2 * (1.0 / 30240.0 + theta2 * (1.0 / 1209600.0)))
            da = 1.0 / 720.0 + theta2 * (2.0 / 30240.0 + theta2 * (3.0 / 1209600.0))
        else:
            t = math.sqrt(theta2)
            cot = 1.0 / math.tan(0.5 * t)
            a = (1.0 - 0.5 * t * cot) / theta2
            da = -1.0 / (theta2 * theta2) + (1.0 + cot * cot) / (8.0 * theta2) + cot / (4.0 * theta2 * t)
        bb = 2.0 * da * wv
        w = (w0, w1, w2)
        v = (v0, v1, v2)
        # Symmetric parts: P = I + a W^2 (both diagonal blocks), Q = a C_2 + b W^2 (lower left), as fast_se3.
        for p in range(3):
            for c in range(3):
                ww = w[p] * w[c]
                P = a * ww
                Q = a * (v[p] * w[c] + w[p] * v[c]) + bb * ww
                if p == c:
                    P += 1.0 - a * theta2
                    Q -= 2.0 * a * wv + bb * theta2
                Jr[p, c] = P
                Jr[p + 3, c + 3] = P
                Jr[p + 3, c] = Q
                Jr[p, c + 3] = 0.0
        for p in range(6):
            for c in range(6):
                Jl[p, c] = Jr[p, c]
        # Skew parts W/2 (diagonal blocks) and V/2 (lower left): added in Jr^-1, subtracted in Jl^-1.
        hw0, hw1, hw2 = 0.5 * w0, 0.5 * w1, 0.5 * w2
        hv0, hv1, hv2 = 0.5 * v0, 0.5 * v1, 0.5 * v2
        for off in (0, 3):
            Jr[off + 0, off + 1] -= hw2
            Jr[off + 0, off + 2] += hw1
            Jr[off + 1, off + 0] += hw2
            Jr[off + 1, off + 2] -= hw0
            Jr[off + 2, off + 0] -= hw1
            Jr[off + 2, off + 1] += hw0
            Jl[off + 0, off + 1] += hw2
            Jl[off + 0, off + 2] -= hw1
            Jl[off + 1, off + 0] -= hw2
            Jl[off + 1, off + 2] += hw0
            Jl[off + 2, off + 0] += hw1
            Jl[off + 2, off + 1] -= hw0
        Jr[3, 1] -= hv2
        Jr[3, 2] += hv1
        Jr[4, 0] += hv2
        Jr[4, 2] -= hv0
        Jr[5, 0] -= hv1
        Jr[5, 1] += hv0
        Jl[3, 1] += hv2
        Jl[3, 2] -= hv1
        Jl[4, 0] -= hv2
        Jl[4, 2] += hv0
        Jl[5, 0] += hv1
        Jl[5, 1] -= hv0
        # Ji = Jl^-1 (-Ad): both block lower triangular [[X, 0], [Y, X]], so Ji = [[X X', 0], [Y X' + X Y', X X']].
        M = minus_ad_z_inv[index[n]]
        for p in range(3):
            for c in range(3):
                xx = 0.0
                yx = 0.0
                for q in range(3):
                    xx += Jl[p, q] * M[q, c]
                    yx += Jl[p + 3, q] * M[q, c] + Jl[p, q] * M[q + 3, c]
                Ji[p, c] = xx
                Ji[p + 3, c + 3] = xx
                Ji[p + 3, c] = yx
                Ji[p, c + 3] = 0.0
        if n < num_forward:
            _add_rows(Ji, Jr, R[index[n]], e[n], weights[n], target[n], out, A, B, r, 6)
        else:
            _add_rows(Jr, Ji, R[index[n]], e[n], weights[n], target[n], out, A, B, r, 6)


@numba.njit(cache=True, nogil=True)
def se2_add_edge_rows(
    e: np.ndarray, index: np.ndarray, R: np.ndarray, minus_ad_z_inv: np.ndarray, weights: np.ndarray,
    num_forward: int, target: np.ndarray, out: np.ndarray,
) -> None:
    """Add every SE(2) edge's normal-equation rows at errors e (E, 3) into out (rows, 3) at target (E, 11):
    Jj = Jr^-1(e), Ji = Jr^-1(-e) (-Ad(Z^-1)), edges from num_forward on used reversed; edge n's R and -Ad(Z^-1)
    are R[index[n]], minus_ad_z_inv[index[n]], its weight weights[n]."""
    Jr = np.empty((3, 3))
    Jl = np.empty((3, 3))
    Ji = np.empty((3, 3))
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    r = np.empty(3)
    for n in range(e.shape[0]):
        _se2_jr_inverse(e[n, 0], e[n, 1], e[n, 2], Jr)
        _se2_jr_inverse(-e[n, 0], -e[n, 1], -e[n, 2], Jl)
        M = minus_ad_z_inv[index[n]]
        for p in range(3):
            for c in range(3):
                Ji[p, c] = Jl[p, 0] * M[0, c] + Jl[p, 1] * M[1, c] + Jl[p, 2] * M[2, c]
        if n < num_forward:
            _add_rows(Ji, Jr, R[index[n]], e[n], weights[n], target[n], out, A, B, r, 3)
        else:
            _add_rows(Jr, Ji, R[index[n]], e[n], weights[n], target[n], out, A, B, r, 3)


@numba.njit(cache=True, nogil=True, inline="always")
def _se2_jr_inverse(rho1: float, rho2: float, theta: float, J: np.ndarray) -> None:
    """Inverse right Jacobian (3, 3) of SE(2) at [rho1, rho2, theta], as geometry.jacobians (same branches)."""
    t2 = theta * theta
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0
        b = theta * (0.5 - t2 / 24.0)
        b2 = 0.5 - t2 / 24.0
        c2 = theta * (1.0 / 6.0 - t2 / 120.0)
    else:
        s, c = math.sin(theta), math.cos(theta)
        a = s / theta
        b = (1.0 - c) / theta
        b2 = (1.0 - c) / t2
        c2 = (theta - s) / t2
    col0 = rho1 * c2 - rho2 * b2
    col1 = rho1 * b2 + rho2 * c2
    det = a * a + b * b
    ia, ib = a / det, b / det
    J[0, 0], J[0, 1], J[1, 0], J[1, 1] = ia, -ib, ib, ia
    J[0, 2] = -(ia * col0 - ib * col1)
    J[1, 2] = -(ib * col0 + ia * col1)
    J[2, 0], J[2, 1], J[2, 2] = 0.0, 0.0, 1.0


@numba.njit(cache=True, nogil=True)
def se3_retract(poses: np.ndarray, nodes: np.ndarray, step: np.ndarray, out: np.ndarray) -> None:
    """out[nodes[n]] = poses[nodes[n]] Exp(step[n]) for SE(3) poses (N, 4, 4) and steps (len(nodes), 6)
    [omega, v] (se3_exp_fast's formulas); the other poses of out are left as they are (out may be poses)."""
    T = np.empty((3, 4))
    for n in range(nodes.shape[0]):
        w0, w1, w2 = step[n, 0], step[n, 1], step[n, 2]
        v0, v1, v2 = step[n, 3], step[n, 4], step[n, 5]
        theta2 = w0 * w0 + w1 * w1 + w2 * w2
        if theta2 < 1e-10:
            a = 1.0 - theta2 / 6.0
            b = 0.5 - theta2 / 24.0
            c = 1.0 / 6.0 - theta2 / 120.0
        else:
            theta = math.sqrt(theta2)
            a = math.sin(theta) / theta
            b = (1.0 - math.cos(theta)) / theta2
            c = (theta - math.sin(theta)) / (theta2 * theta)
        # R = I + a [w]x + b (w w^T - |w|^2 I); t = v + b (w x v) + c w x (w x v)
        w = (w0, w1, w2)
        for r in range(3):
            for q in range(3):
                T[r, q] = b * w[r] * w[q]
            T[r, r] += 1.0 - b * theta2
        T[0, 1] -= a * w2
        T[0, 2] += a * w1
        T[1, 0] += a * w2
        T[1, 2] -= a * w0
        T[2, 0] -= a * w1
        T[2, 1] += a * w0
        c0, c1, c2 = w1 * v2 - w2 * v1, w2 * v0 - w0 * v2, w0 * v1 - w1 * v0
        T[0, 3] = v0 + b * c0 + c * (w1 * c2 - w2 * c1)
        T[1, 3] = v1 + b * c1 + c * (w2 * c0 - w0 * c2)
        T[2, 3] = v2 + b * c2 + c * (w0 * c1 - w1 * c0)
        f = nodes[n]
        for r in range(3):  # row by row, read before written: out may be poses itself
            x0, x1, x2, x3 = poses[f, r, 0], poses[f, r, 1], poses[f, r, 2], poses[f, r, 3]
            for q in range(3):
                out[f, r, q] = x0 * T[0, q] + x1 * T[1, q] + x2 * T[2, q]
            out[f, r, 3] = x0 * T[0, 3] + x1 * T[1, 3] + x2 * T[2, 3] + x3
        out[f, 3, 0], out[f, 3, 1], out[f, 3, 2], out[f, 3, 3] = 0.0, 0.0, 0.0, 1.0


@numba.njit(cache=True, nogil=True)
def se2_retract(poses: np.ndarray, nodes: np.ndarray, step: np.ndarray, out: np.ndarray) -> None:
    """out[nodes[n]] = poses[nodes[n]] Exp(step[n]) for SE(2) poses (N, 3, 3) and steps (len(nodes), 3)
    [vx, vy, theta] (geometry.se2.se2_exp's formulas); the other poses of out are left as they are (out may be
    poses)."""
    for n in range(nodes.shape[0]):
        vx, vy, theta = step[n, 0], step[n, 1], step[n, 2]
        t2 = theta * theta
        if t2 < 1e-10:
            a, b = 1.0 - t2 / 6.0, theta * (0.5 - t2 / 24.0)
        else:
            a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta
        x, y = a * vx - b * vy, b * vx + a * vy
        c, s = math.cos(theta), math.sin(theta)
        f = nodes[n]
        for r in range(2):  # row by row, read before written: out may be poses itself
            p0, p1, p2 = poses[f, r, 0], poses[f, r, 1], poses[f, r, 2]
            out[f, r, 0] = p0 * c + p1 * s
            out[f, r, 1] = -p0 * s + p1 * c
            out[f, r, 2] = p0 * x + p1 * y + p2
        out[f, 2, 0], out[f, 2, 1], out[f, 2, 2] = 0.0, 0.0, 1.0
