"""Whitened stereo reprojection residuals (u_left, v, u_right) and their Jacobians, stored one contiguous row per
component ((3, O), (3, 10, O)) so that the element-wise passes over thousands of observations run on long
unit-stride rows. Shared by the motion-only refinement and the windowed bundle adjustment, whose hot loops use the
compiled single-pass versions (numba: the motion-only ones at the end of this module, the bundle adjustment's in
mapping/bundle_kernels.py); the numpy rows are their tested reference.

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in metres.
"""

from __future__ import annotations

import numba
import numpy as np

from vslam.geometry.camera import StereoCamera

# Rows of the Jacobian stack returned by residual_jacobians.
POSE = slice(0, 6)
RESIDUAL = 6
OFFSET = 7
POINT = slice(8, 11)


def upper_entries(W: np.ndarray) -> np.ndarray:
    """The six upper-triangle entries (6, O) of upper-triangular 3x3 whitening matrices W (O, 3, 3), in the order
    w00, w01, w02, w11, w12, w22, each a contiguous row."""
    return np.ascontiguousarray(W[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].T)


def camera_points(blocks: list[slice], T_c_w: np.ndarray, points_obs: np.ndarray) -> np.ndarray:
    """Camera-frame points (3, O) in metres of observations sorted by keyframe (`blocks[k]` is keyframe k's run),
    from the observed world points (3, O) and the inverse poses T_c_w (K, 4, 4)."""
    X = np.empty_like(points_obs)
    for k, sl in enumerate(blocks):  # K keyframes: one small matrix product each
        X[:, sl] = T_c_w[k, :3, :3] @ points_obs[:, sl] + T_c_w[k, :3, 3:]
    return X


def whitened_residuals(
    meas: np.ndarray, X: np.ndarray, camera: StereoCamera, W: np.ndarray, offset: float = 0.0
) -> np.ndarray:
    """Whitened residuals (3, O) of camera-frame points X (3, O): W (meas - predicted (u_l, v, u_r)), with meas
    (3, O) px (u_r = 0 where it is not used: W has no weight there) and W's upper entries (6, O). A disparity
    offset (px) is one the measured disparities lack: measured d = fx b / z - offset, so u_r = u_l - d."""
    iz = 1.0 / np.maximum(X[2], 1e-6)
    u = camera.fx * X[0] * iz + camera.cx
    r0 = meas[0] - u
    r1 = meas[1] - (camera.fy * X[1] * iz + camera.cy)
    r2 = meas[2] - (u - camera.bf * iz + offset)
    out = np.empty_like(X)
    out[0] = W[0] * r0 + W[1] * r1 + W[2] * r2
    out[1] = W[3] * r1 + W[4] * r2
    out[2] = W[5] * r2
    return out


def residual_jacobians(
    X: np.ndarray, R: np.ndarray, blocks: list[slice], camera: StereoCamera, W: np.ndarray, rw: np.ndarray,
    points: bool = True,
) -> np.ndarray:
    """Whitened Jacobians of the predictions beside the residuals, observations sorted by keyframe: J (3, 11, O) =
    [pose (rot, trans) | whitened residual | disparity offset | world point] (rows POSE, RESIDUAL, OFFSET, POINT;
    (3, 8, O) without the point rows when `points` is False), from camera-frame points X (3, O), rotations R_c_w
    (K, 3, 3), W's upper entries (6, O) and whitened residuals rw (3, O). The residual row makes each
    normal-equation block and its gradient one product."""
    # W @ Jproj, with Jproj = d(u_l, v, u_r)/dX_c = [[a, 0, c0], [0, b, c1], [a, 0, c2]],
    # a = fx/z, b = fy/z, c0 = -fx x/z^2, c1 = -fy y/z^2, c2 = c0 + bf/z^2.
    x, y, z = X
    iz = 1.0 / np.maximum(z, 1e-6)
    a, b = camera.fx * iz, camera.fy * iz
    c0 = -a * x * iz
    c1 = -b * y * iz
    c2 = c0 + camera.bf * iz * iz
    w00, w01, w02, w11, w12, w22 = W
    J = np.empty((3, 11 if points else 8, len(x)))
    WJ = J[:, 3:6]  # -(W Jproj): the translation rows, dX_c/dv = -I
    WJ[0, 0] = -(w00 + w02) * a
    WJ[0, 1] = -w01 * b
    WJ[0, 2] = -(w00 * c0 + w01 * c1 + w02 * c2)
    WJ[1, 0] = -w12 * a
    WJ[1, 1] = -w11 * b
    WJ[1, 2] = -(w11 * c1 + w12 * c2)
    WJ[2, 0] = -w22 * a
    WJ[2, 1] = 0.0
    WJ[2, 2] = -w22 * c2
    # X_c(T Exp(d)) = Exp(-d) X_c  ->  dX_c/d[w, v] = [ [X_c]x , -I ];  dX_c/dX_w = R_c_w.
    # Row q of W Jproj times [X]x is the cross product q x X (here written with -WJ).
    J[:, 0] = WJ[:, 2] * y - WJ[:, 1] * z
    J[:, 1] = WJ[:, 0] * z - WJ[:, 2] * x
    J[:, 2] = WJ[:, 1] * x - WJ[:, 0] * y
    J[:, RESIDUAL] = rw
    # The offset moves the predicted u_r by +1 px: column 2 of W.
    J[0, OFFSET], J[1, OFFSET], J[2, OFFSET] = w02, w12, w22
    if points:
        for k, sl in enumerate(blocks):
            # Jp[q] = (W Jproj)[q] R  ->  row-wise R^T (W Jproj)[q]^T, three (3, 3) x (3, n) products
            np.matmul(-R[k].T, WJ[:, :, sl], out=J[:, POINT, sl])
    return J


def chi2_values(rw: np.ndarray) -> np.ndarray:
    """Squared norms (O,) of whitened residuals (3, O)."""
    return rw[0] * rw[0] + rw[1] * rw[1] + rw[2] * rw[2]


# ---------------------------------------------------------------- compiled single-pass kernels (numba)
# The motion-only refinement linearises ~13 times per frame over ~1500 points; in numpy each linearisation is a
# dozen passes over (3, m) rows and a (6, 3m) x (3m, 7) product. One compiled loop per point computes the same
# residual, Jacobian and normal-equation terms in registers (same formulas as whitened_residuals and
# residual_jacobians above; sums in another order, so results agree to rounding, ~1e-16 relative).


@numba.njit(cache=True, nogil=True)
def _stereo_whitening_kernel(
    X: np.ndarray, R: np.ndarray, cov_w: np.ndarray, has_cov: bool, sigma_px: np.ndarray, sigma_d: np.ndarray,
    stereo: np.ndarray, fx: float, fy: float, bf: float,
) -> np.ndarray:
    """Per observation, the upper entries (6, O) of W (see stereo_whitening)."""
    n = X.shape[1]
    W = np.empty((6, n))
    for i in range(n):
        s2 = sigma_px[i] * sigma_px[i]
        st = stereo[i]
        s00 = s2
        s01 = 0.0
        s02 = s2 if st else 0.0
        s11 = s2
        s12 = 0.0
        s22 = s2 + sigma_d[i] * sigma_d[i] if st else 1.0
        if has_cov:
            # C = R cov_w R^T (camera frame), then S += Jp C Jp^T with Jp = d(u_l, v, u_r)/dX_c.
            C = np.empty((3, 3))
            for r in range(3):
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += R[r, k] * (cov_w[i, k, 0] * R[c, 0] + cov_w[i, k, 1] * R[c, 1]
                                          + cov_w[i, k, 2] * R[c, 2])
                    C[r, c] = acc
            x, y = X[0, i], X[1, i]
            z = max(X[2, i], 1e-6)
            iz = 1.0 / z
            j00 = fx * iz
            j02 = -fx * x * iz * iz
            j11 = fy * iz
            j12 = -fy * y * iz * iz
            j22 = -(fx * x - bf) * iz * iz
            # rows of Jp: q0 = (j00, 0, j02), q1 = (0, j11, j12), q2 = (j00, 0, j22)
            a0 = j00 * C[0, 0] + j02 * C[2, 0]
            a1 = j00 * C[0, 1] + j02 * C[2, 1]
            a2 = j00 * C[0, 2] + j02 * C[2, 2]
            b0 = j11 * C[1, 0] + j12 * C[2, 0]
            b1 = j11 * C[1, 1] + j12 * C[2, 1]
            b2 = j11 * C[1, 2] + j12 * C[2, 2]
            c0 = j00 * C[0, 0] + j22 * C[2, 0]
            c1 = j00 * C[0, 1] + j22 * C[2, 1]
            c2 = j00 * C[0, 2] + j22 * C[2, 2]
            s00 += a0 * j00 + a2 * j02
            s01 += a1 * j11 + a2 * j12
            s11 += b1 * j11 + b2 * j12
            if st:
                s02 += a0 * j00 + a2 * j22
                s12 += b0 * j00 + b2 * j22
                s22 += c0 * j00 + c2 * j22
        if not st:
            s02 = 0.0
            s12 = 0.0
            s22 = 1.0
        # W = U^-1 for S = U U^T, U upper triangular (a Cholesky factorisation taken from the last row up): the
        # upper-triangular W with positive diagonal and W^T W = S^-1, the same W as the Cholesky factor of S^-1, but
        # through Schur complements instead of S's adjugate and determinant, so a map point whose covariance is
        # huge along one direction (S near rank one) keeps its digits (the adjugate lost them all from about
        # 1e5 m^2: W^T W S - I reached 1e2, or NaN).
        u22 = np.sqrt(s22)
        u12 = s12 / u22
        u02 = s02 / u22
        u11 = np.sqrt(s11 - u12 * u12)
        u01 = (s01 - u02 * u12) / u11
        u00 = np.sqrt(s00 - u01 * u01 - u02 * u02)
        W[0, i] = 1.0 / u00
        W[1, i] = -u01 / (u00 * u11)
        W[2, i] = (u01 * u12 - u02 * u11) / (u00 * u11 * u22) if st else 0.0
        W[3, i] = 1.0 / u11
        W[4, i] = -u12 / (u11 * u22) if st else 0.0
        W[5, i] = 1.0 / u22 if st else 0.0
    return W


def stereo_whitening(
    sigma_px: np.ndarray, sigma_d: np.ndarray | float, stereo: np.ndarray, camera: StereoCamera,
    X: np.ndarray | None = None, R_c_w: np.ndarray | None = None, point_cov_w: np.ndarray | None = None,
) -> np.ndarray:
    """Upper entries (6, O) of the whitening W (W^T W = S^-1) of (u_l, v, u_r) residuals: S = the measurement
    covariance of keypoint noise sigma_px (O,) and disparity noise sigma_d px (see motion.measurement_covariance)
    plus, when point_cov_w is given, the world point covariances (O, 3, 3) m^2 rotated by R_c_w (3, 3) and
    projected at the camera-frame points X (3, O) m; u_r gets no weight where `stereo` (O,) is False. The same as
    upper_entries(motion.whitening(...)) in one compiled pass."""
    n = len(stereo)
    has_cov = point_cov_w is not None
    cov = np.ascontiguousarray(point_cov_w, dtype=np.float64) if has_cov else np.zeros((1, 3, 3))
    X = np.zeros((3, n)) if X is None else np.ascontiguousarray(X, dtype=np.float64)
    R = np.eye(3) if R_c_w is None else np.ascontiguousarray(R_c_w, dtype=np.float64)
    sd = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma_d, dtype=np.float64), (n,)))
    return _stereo_whitening_kernel(X, R, cov, has_cov, np.ascontiguousarray(sigma_px, dtype=np.float64), sd,
                                    np.ascontiguousarray(stereo, dtype=np.bool_), camera.fx, camera.fy, camera.bf)



@numba.njit(cache=True, nogil=True)
def whitened_pose_jacobian(J: np.ndarray, fx: float, fy: float, bf: float, x: float, y: float, z: float, iz: float,
                           w00: float, w01: float, w02: float, w11: float, w12: float, w22: float) -> None:
    """Fill J[:, :6] (3, >= 6) with the whitened stereo residual's Jacobian [rotation | translation] for the
    camera-frame point (x, y, z) m (iz = 1 / z) and W's upper entries: translation columns -(W Jproj), rotation
    columns (row q) x X_c."""
    a = fx * iz
    b = fy * iz
    c0 = -a * x * iz
    c1 = -b * y * iz
    c2 = c0 + bf * iz * iz
    J[0, 3] = -(w00 + w02) * a
    J[0, 4] = -w01 * b
    J[0, 5] = -(w00 * c0 + w01 * c1 + w02 * c2)
    J[1, 3] = -w12 * a
    J[1, 4] = -w11 * b
    J[1, 5] = -(w11 * c1 + w12 * c2)
    J[2, 3] = -w22 * a
    J[2, 4] = 0.0
    J[2, 5] = -w22 * c2
    for q in range(3):
        J[q, 0] = J[q, 5] * y - J[q, 4] * z
        J[q, 1] = J[q, 3] * z - J[q, 5] * x
        J[q, 2] = J[q, 4] * x - J[q, 3] * y

@numba.njit(cache=True, nogil=True)
def _pose_system_kernel(
    R: np.ndarray, t: np.ndarray, pts: np.ndarray, meas: np.ndarray, W: np.ndarray, fx: float, fy: float,
    cx: float, cy: float, bf: float, huber: np.ndarray, robust: bool, weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normal equations [H | g] (6, 7), chi2 (O,) and camera depths z (O,) (see pose_normal_equations)."""
    n = pts.shape[1]
    Hg = np.zeros((6, 7))
    chi2 = np.empty(n)
    zc = np.empty(n)
    J = np.empty((3, 6))
    for i in range(n):
        p0, p1, p2 = pts[0, i], pts[1, i], pts[2, i]
        x = R[0, 0] * p0 + R[0, 1] * p1 + R[0, 2] * p2 + t[0]
        y = R[1, 0] * p0 + R[1, 1] * p1 + R[1, 2] * p2 + t[1]
        z = R[2, 0] * p0 + R[2, 1] * p1 + R[2, 2] * p2 + t[2]
        zc[i] = z
        iz = 1.0 / max(z, 1e-6)
        w00, w01, w02, w11, w12, w22 = W[0, i], W[1, i], W[2, i], W[3, i], W[4, i], W[5, i]
        u = fx * x * iz + cx
        r0 = meas[0, i] - u
        r1 = meas[1, i] - (fy * y * iz + cy)
        r2 = meas[2, i] - (u - bf * iz)
        e0 = w00 * r0 + w01 * r1 + w02 * r2
        e1 = w11 * r1 + w12 * r2
        e2 = w22 * r2
        c2v = e0 * e0 + e1 * e1 + e2 * e2
        chi2[i] = c2v
        wt = weight[i]
        if wt == 0.0:
            continue
        if robust:
            e = np.sqrt(c2v)
            if e > huber[i]:
                wt *= huber[i] / max(e, 1e-12)
        whitened_pose_jacobian(J, fx, fy, bf, x, y, z, iz, w00, w01, w02, w11, w12, w22)
        for q in range(3):
            rq = e0 if q == 0 else (e1 if q == 1 else e2)
            for a_ in range(6):
                ja = wt * J[q, a_]
                for b_ in range(a_, 6):
                    Hg[a_, b_] += ja * J[q, b_]
                Hg[a_, 6] += ja * rq
    for a_ in range(6):
        for b_ in range(a_):
            Hg[a_, b_] = Hg[b_, a_]
    return Hg, chi2, zc


def pose_normal_equations(
    T_c_w: np.ndarray, pts: np.ndarray, meas: np.ndarray, W: np.ndarray, camera: StereoCamera, huber: np.ndarray,
    robust: bool, weight: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion-only Gauss-Newton terms at the inverse pose T_c_w (4, 4) of world points pts (3, O) m with stereo
    measurements meas (3, O) px (u_r = 0 where W's upper entries (6, O) give it no weight): [H | g] (6, 7) =
    sum_o w_o J_o^T [J_o | rw_o] over the whitened pose Jacobians ([rot, trans], right perturbation of T_w_c) with
    w_o = weight_o (O,) times the Huber weight of threshold huber (O,) when `robust`; also chi2 (O,) and camera
    depths z (O,) m of every observation."""
    return _pose_system_kernel(np.ascontiguousarray(T_c_w[:3, :3]), np.ascontiguousarray(T_c_w[:3, 3]), pts, meas, W,
                               camera.fx, camera.fy, camera.cx, camera.cy, camera.bf,
                               np.ascontiguousarray(huber, dtype=np.float64), bool(robust),
                               np.ascontiguousarray(weight, dtype=np.float64))
