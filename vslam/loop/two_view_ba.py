"""Two-view stereo bundle adjustment: the relative pose of two stereo keyframes and the matched points, jointly.

Each matched feature k is a 3-D point Y_k in the older keyframe's camera frame (i) seen in both keyframes as a
stereo measurement (u_left, v, u_right) in pixels; u_right is absent (masked) where a keyframe has no depth for
it. Unknowns: T_ij (query j -> candidate i, right perturbation T_ij·Exp(δ), δ = [rotation, translation]) and all
Y_k. The point blocks are eliminated with the Schur complement, vectorised over points, so a step costs O(N);
the reduced 6x6 matrix at the solution is the information of T_ij marginalised over the points (unit pixel noise).
Unlike PnP on fixed stereo points, the depth noise of both keyframes enters the estimate and its information.
"""

from __future__ import annotations

import numpy as np

from vslam.geometry.camera import pose_jacobian, stereo_jacobian as camera_stereo_jacobian
from vslam.geometry.se3 import se3_exp


def stereo_project(p: np.ndarray, K: np.ndarray, baseline: float) -> np.ndarray:
    """Stereo pixels (N, 3) = (u_left, v, u_right) of points p (N, 3) in the left camera frame, metres."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return np.c_[fx * x / z + cx, fy * y / z + cy, fx * (x - baseline) / z + cx]


def stereo_jacobian(p: np.ndarray, K: np.ndarray, baseline: float) -> np.ndarray:
    """d(u_left, v, u_right)/d(x, y, z) at points p (N, 3): shape (N, 3, 3)."""
    return camera_stereo_jacobian(p, K[0, 0], K[1, 1], K[0, 0] * baseline)


def stereo_measurements(uv: np.ndarray, points_c: np.ndarray, K: np.ndarray, baseline: float):
    """(measurements (N, 3) = (u, v, u_right), has_depth (N,)) from pixels (N, 2) and camera points (N, 3);
    u_right = u - fx·b/z where the point is finite and in front, else 0 and masked."""
    z = points_c[:, 2].astype(np.float64)
    has = np.isfinite(points_c).all(axis=1) & (z > 0)
    disparity = np.where(has, K[0, 0] * baseline / np.where(has, z, 1.0), 0.0)
    u = uv[:, 0].astype(np.float64)
    return np.c_[u, uv[:, 1].astype(np.float64), np.where(has, u - disparity, 0.0)], has


def residuals_and_jacobians(
    T_ij: np.ndarray,
    Y: np.ndarray,
    m_i: np.ndarray,
    has_i: np.ndarray,
    m_j: np.ndarray,
    has_j: np.ndarray,
    K: np.ndarray,
    baseline: float,
):
    """Masked stereo residuals r_i, r_j (N, 3) px, Jacobians dr_i/dY (N, 3, 3), dr_j/dδ (N, 3, 6), dr_j/dY,
    and the depth of each point in the query camera (N,)."""
    R, t = T_ij[:3, :3], T_ij[:3, 3]
    mask_i = np.c_[np.ones((len(Y), 2)), has_i].astype(np.float64)
    mask_j = np.c_[np.ones((len(Y), 2)), has_j].astype(np.float64)
    r_i = (stereo_project(Y, K, baseline) - m_i) * mask_i
    q = (Y - t) @ R  # Y in the query frame: T_ij^-1 Y; and Exp(-δ) q ≈ q + [q]x ω - v
    r_j = (stereo_project(q, K, baseline) - m_j) * mask_j
    Ji_Y = stereo_jacobian(Y, K, baseline) * mask_i[:, :, None]
    Jq = stereo_jacobian(q, K, baseline) * mask_j[:, :, None]
    Jj_d = pose_jacobian(Jq, q)
    Jj_Y = Jq @ R.T
    return r_i, r_j, Ji_Y, Jj_d, Jj_Y, q[:, 2]


def _huber_weights(r: np.ndarray, huber_px: float) -> np.ndarray:
    """IRLS weights (N,) of the Huber kernel on the norms of residual rows (N, 3)."""
    n = np.linalg.norm(r, axis=1)
    return np.where(n <= huber_px, 1.0, huber_px / np.maximum(n, 1e-12))


def _reduced_system(T_ij, Y, m_i, has_i, m_j, has_j, K, baseline, huber_px):
    """Schur-reduced pose system (S (6, 6), rhs (6,)) and the point blocks needed to back-substitute."""
    r_i, r_j, Ji_Y, Jj_d, Jj_Y, z_j = residuals_and_jacobians(T_ij, Y, m_i, has_i, m_j, has_j, K, baseline)
    w_i = _huber_weights(r_i, huber_px)
    w_j = _huber_weights(r_j, huber_px) * (z_j > 0)
    H_cc = np.einsum("n,nki,nkj->ij", w_j, Jj_d, Jj_d)
    H_cp = np.einsum("n,nki,nkj->nij", w_j, Jj_d, Jj_Y)
    # A point seen without depth in both keyframes would have a singular block; the tiny ridge keeps it finite.
    H_pp = np.einsum("n,nki,nkj->nij", w_i, Ji_Y, Ji_Y) + np.einsum("n,nki,nkj->nij", w_j, Jj_Y, Jj_Y)
    H_pp_inv = np.linalg.inv(H_pp + 1e-9 * np.eye(3))
    g_c = np.einsum("n,nki,nk->i", w_j, Jj_d, r_j)
    g_p = np.einsum("n,nki,nk->ni", w_i, Ji_Y, r_i) + np.einsum("n,nki,nk->ni", w_j, Jj_Y, r_j)
    HcpHinv = np.einsum("nij,njk->nik", H_cp, H_pp_inv)
    S = H_cc - np.einsum("nik,nlk->il", HcpHinv, H_cp)
    rhs = g_c - np.einsum("nik,nk->i", HcpHinv, g_p)
    return S, rhs, H_cp, H_pp_inv, g_p


def two_view_bundle_adjustment(
    T_ij: np.ndarray,
    Y: np.ndarray,
    m_i: np.ndarray,
    has_i: np.ndarray,
    m_j: np.ndarray,
    has_j: np.ndarray,
    K: np.ndarray,
    baseline: float,
    huber_px: float = 2.0,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton (Huber IRLS) on both keyframes' stereo reprojection errors; returns (T_ij, Y (N, 3) in the
    candidate frame, 6x6 marginal information of T_ij for unit pixel noise)."""
    T, Y = T_ij.copy(), np.asarray(Y, dtype=np.float64).copy()
    args = (m_i, has_i, m_j, has_j, K, baseline, huber_px)
    for _ in range(iterations):
        S, rhs, H_cp, H_pp_inv, g_p = _reduced_system(T, Y, *args)
        try:
            d_pose = -np.linalg.solve(S, rhs)
        except np.linalg.LinAlgError:
            break
        d_pts = -np.einsum("nij,nj->ni", H_pp_inv, g_p + np.einsum("nij,i->nj", H_cp, d_pose))
        T = T @ se3_exp(d_pose)
        Y = Y + d_pts
        if np.linalg.norm(d_pose) < 1e-10:
            break
    S = _reduced_system(T, Y, *args)[0]
    return T, Y, 0.5 * (S + S.T)
