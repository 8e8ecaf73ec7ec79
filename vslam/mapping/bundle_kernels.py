"""The windowed bundle adjustment's compiled single-pass kernels (numba): per observation, the camera-frame point,
whitened residual and chi2, and the weighted normal equations (camera block, coupling, per-point blocks). The same
formulas as tracking.whitened_stereo's numpy rows (camera_points, whitened_residuals, residual_jacobians), which are
their tested reference; sums in another order, so results agree to rounding.

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in metres.
"""

from __future__ import annotations

import numba
import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.tracking.whitened_stereo import whitened_pose_jacobian


@numba.njit(cache=True, nogil=True)
def _bundle_residual_kernel(
    R: np.ndarray, t: np.ndarray, kf: np.ndarray, points: np.ndarray, pt: np.ndarray, meas: np.ndarray,
    W: np.ndarray, offset: float, fx: float, fy: float, cx: float, cy: float, bf: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points (3, O), whitened residuals (3, O) and chi2 (O,) (see bundle_residuals)."""
    n = kf.shape[0]
    X = np.empty((3, n))
    rw = np.empty((3, n))
    chi2 = np.empty(n)
    for i in range(n):
        k, p = kf[i], pt[i]
        p0, p1, p2 = points[p, 0], points[p, 1], points[p, 2]
        x = R[k, 0, 0] * p0 + R[k, 0, 1] * p1 + R[k, 0, 2] * p2 + t[k, 0]
        y = R[k, 1, 0] * p0 + R[k, 1, 1] * p1 + R[k, 1, 2] * p2 + t[k, 1]
        z = R[k, 2, 0] * p0 + R[k, 2, 1] * p1 + R[k, 2, 2] * p2 + t[k, 2]
        X[0, i], X[1, i], X[2, i] = x, y, z
        iz = 1.0 / max(z, 1e-6)
        u = fx * x * iz + cx
        r0 = meas[0, i] - u
        r1 = meas[1, i] - (fy * y * iz + cy)
        r2 = meas[2, i] - (u - bf * iz + offset)
        e0 = W[0, i] * r0 + W[1, i] * r1 + W[2, i] * r2
        e1 = W[3, i] * r1 + W[4, i] * r2
        e2 = W[5, i] * r2
        rw[0, i], rw[1, i], rw[2, i] = e0, e1, e2
        chi2[i] = e0 * e0 + e1 * e1 + e2 * e2
    return X, rw, chi2


def bundle_residuals(
    T_c_w: np.ndarray, kf: np.ndarray, points: np.ndarray, pt: np.ndarray, meas: np.ndarray, W: np.ndarray,
    camera: StereoCamera, offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points X (3, O) m, whitened residuals (3, O) and chi2 (O,) of observations of points (P, 3)
    (world, m) `pt` (O,) from keyframes `kf` (O,) with inverse poses T_c_w (K, 4, 4): as camera_points,
    whitened_residuals and chi2_values in one compiled pass (meas (3, O) px, W's upper entries (6, O), disparity
    offset px)."""
    return _bundle_residual_kernel(np.ascontiguousarray(T_c_w[:, :3, :3]), np.ascontiguousarray(T_c_w[:, :3, 3]),
                                   kf, np.ascontiguousarray(points, dtype=np.float64), pt, meas, W, float(offset),
                                   camera.fx, camera.fy, camera.cx, camera.cy, camera.bf)


@numba.njit(cache=True, nogil=True)
def _bundle_system_kernel(
    X: np.ndarray, rw: np.ndarray, W: np.ndarray, R: np.ndarray, kf: np.ndarray, free_slot: np.ndarray,
    pt: np.ndarray, w: np.ndarray, n_points: int, n_cam: int, with_offset: bool, fx: float, fy: float, bf: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hcc (C, C), bc (C,), Wf (C, 3P), Hpp (P, 3, 3), bp (P, 3) (see bundle_normal_equations)."""
    n = kf.shape[0]
    C = n_cam
    Hcc = np.zeros((C, C))
    bc = np.zeros(C)
    Wf = np.zeros((C, 3 * n_points))
    Hpp = np.zeros((n_points, 3, 3))
    bp = np.zeros((n_points, 3))
    Jc = np.empty((3, 6))
    Jp = np.empty((3, 3))
    Jo = np.empty(3)
    r = np.empty(3)
    for i in range(n):
        wt = w[i]
        if wt == 0.0:
            continue
        x, y, z = X[0, i], X[1, i], X[2, i]
        iz = 1.0 / max(z, 1e-6)
        w00, w01, w02, w11, w12, w22 = W[0, i], W[1, i], W[2, i], W[3, i], W[4, i], W[5, i]
        whitened_pose_jacobian(Jc, fx, fy, bf, x, y, z, iz, w00, w01, w02, w11, w12, w22)
        k = kf[i]
        for q in range(3):
            # point rows: (W Jproj)[q] R_c_w = -(translation row q) R_c_w
            for j in range(3):
                Jp[q, j] = -(Jc[q, 3] * R[k, 0, j] + Jc[q, 4] * R[k, 1, j] + Jc[q, 5] * R[k, 2, j])
            r[q] = rw[q, i]
        Jo[0], Jo[1], Jo[2] = w02, w12, w22
        p = pt[i]
        for a_ in range(3):
            sp = 0.0
            so = 0.0
            for q in range(3):
                sp += Jp[q, a_] * r[q]
                so += Jp[q, a_] * Jo[q]
            bp[p, a_] += wt * sp
            if with_offset:
                Wf[C - 1, 3 * p + a_] += wt * so
            for b_ in range(3):
                s = 0.0
                for q in range(3):
                    s += Jp[q, a_] * Jp[q, b_]
                Hpp[p, a_, b_] += wt * s
        if with_offset:
            Hcc[C - 1, C - 1] += wt * (Jo[0] * Jo[0] + Jo[1] * Jo[1] + Jo[2] * Jo[2])
            bc[C - 1] += wt * (Jo[0] * r[0] + Jo[1] * r[1] + Jo[2] * r[2])
        f = free_slot[k]
        if f < 0:
            continue
        o6 = 6 * f
        for a_ in range(6):
            s_b = 0.0
            s_o = 0.0
            for q in range(3):
                s_b += Jc[q, a_] * r[q]
                s_o += Jc[q, a_] * Jo[q]
            bc[o6 + a_] += wt * s_b
            if with_offset:
                Hcc[o6 + a_, C - 1] += wt * s_o
            for b_ in range(a_, 6):
                s = 0.0
                for q in range(3):
                    s += Jc[q, a_] * Jc[q, b_]
                Hcc[o6 + a_, o6 + b_] += wt * s
            for j in range(3):
                s = 0.0
                for q in range(3):
                    s += Jc[q, a_] * Jp[q, j]
                Wf[o6 + a_, 3 * p + j] += wt * s
    for f in range(C // 6):
        o6 = 6 * f
        for a_ in range(6):
            for b_ in range(a_):
                Hcc[o6 + a_, o6 + b_] = Hcc[o6 + b_, o6 + a_]
    if with_offset:
        for a_ in range(C - 1):
            Hcc[C - 1, a_] = Hcc[a_, C - 1]
    return Hcc, bc, Wf, Hpp, bp


def bundle_normal_equations(
    X: np.ndarray, rw: np.ndarray, W: np.ndarray, R_c_w: np.ndarray, kf: np.ndarray, free_slot: np.ndarray,
    pt: np.ndarray, w: np.ndarray, n_points: int, with_offset: bool, camera: StereoCamera,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted normal equations of the windowed BA from camera-frame points X (3, O) m, whitened residuals
    rw (3, O), W's upper entries (6, O), rotations R_c_w (K, 3, 3), each observation's keyframe kf (O,) and point
    pt (O,), the free slot of each keyframe free_slot (K,) (-1: fixed) and weights w (O,): camera unknowns
    c = [6 per free keyframe ([rot, trans]) (+ the disparity offset)], Hcc (C, C), bc (C,), the coupling Wf (C, 3P)
    with the points, and per point Hpp (P, 3, 3), bp (P, 3). The offset's coupling with the points is Wf's last row.
    The sums of residual_jacobians' rows in one compiled pass."""
    n_cam = 6 * int(np.sum(free_slot >= 0)) + int(with_offset)
    return _bundle_system_kernel(X, rw, W, np.ascontiguousarray(R_c_w, dtype=np.float64), kf, free_slot, pt,
                                 np.ascontiguousarray(w, dtype=np.float64), int(n_points), n_cam, bool(with_offset),
                                 camera.fx, camera.fy, camera.bf)
