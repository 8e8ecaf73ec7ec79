"""Windowed bundle adjustment of the newest keyframes and the points they see: stereo reprojection error
(u_left, v, u_right), Huber kernel, Levenberg-Marquardt with the points eliminated by the Schur complement.

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in world
coordinates (metres). The oldest keyframe of the window is held fixed (it anchors the gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from vslam.frontend.motion import CHI2_MONO, CHI2_STEREO, measurement_covariance, project_stereo_camera, whitening
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp, se3_inverse


@dataclass
class BundleProblem:
    """Observations of a window: keyframe slot (O,), point slot (O,), measurement (O, 3) with nan u_right for mono,
    stereo flag (O,), keypoint sigma (O,) px, disparity sigma (px); initial poses (K, 4, 4) and points (P, 3);
    `fixed` (K,) bool."""

    kf: np.ndarray
    pt: np.ndarray
    meas: np.ndarray
    stereo: np.ndarray
    sigma: np.ndarray
    sigma_d: float
    poses: np.ndarray
    points: np.ndarray
    fixed: np.ndarray


@dataclass
class BundleResult:
    """Refined poses (K, 4, 4), points (P, 3), point information matrices (P, 3, 3), inlier mask (O,), and the
    total cost before and after (sum of Huber-weighted whitened squared errors)."""

    poses: np.ndarray
    points: np.ndarray
    point_info: np.ndarray
    inliers: np.ndarray
    cost_before: float
    cost_after: float


def inverse_3x3(A: np.ndarray) -> np.ndarray:
    """Inverses (N, 3, 3) of a stack of 3x3 matrices by the adjugate (one vectorised pass, no LAPACK per matrix)."""
    r0, r1, r2 = A[:, 0], A[:, 1], A[:, 2]
    c0, c1, c2 = np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)
    det = np.einsum("ni,ni->n", r0, c0)
    return np.stack([c0, c1, c2], axis=2) / det[:, None, None]


def _camera_points(prob: BundleProblem, poses: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (O, 3) of all observations and the rotations R_c_w (O, 3, 3) that produced them."""
    T_c_w = se3_inverse(poses)  # the K keyframes, then gathered per observation
    R = T_c_w[prob.kf, :3, :3]
    X = np.einsum("oij,oj->oi", R, points[prob.pt]) + T_c_w[prob.kf, :3, 3]
    return X, R


def _whitened_residuals(prob: BundleProblem, X: np.ndarray, camera: StereoCamera, W: np.ndarray) -> np.ndarray:
    """Whitened residuals (O, 3) of camera-frame points X (O, 3): W (meas - predicted (u_l, v, u_r))."""
    z = np.maximum(X[:, 2], 1e-6)
    u = camera.fx * X[:, 0] / z + camera.cx
    r = np.nan_to_num(prob.meas - np.stack([u, camera.fy * X[:, 1] / z + camera.cy, u - camera.bf / z], axis=1))
    return np.einsum("oij,oj->oi", W, r)


def _jacobians(X: np.ndarray, R: np.ndarray, camera: StereoCamera, W: np.ndarray) -> np.ndarray:
    """Whitened Jacobians (O, 3, 9): pose [rot, trans] (6 columns) then world point (3 columns)."""
    _, Jproj = project_stereo_camera(X, camera)
    WJ = W @ Jproj
    # X_c(T Exp(d)) = Exp(-d) X_c  ->  dX_c/d[w, v] = [ [X_c]x , -I ];  dX_c/dX_w = R_c_w.
    # Row a of WJ times [X]x is (a x X): a cross product instead of a batched 3x3 product.
    return np.concatenate([np.cross(WJ, X[:, None, :]), -WJ, WJ @ R], axis=2)


def _robust_weights(rw: np.ndarray, stereo: np.ndarray, huber: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation Huber weights (O,) and chi2 values (O,) of whitened residuals."""
    chi2 = np.sum(rw * rw, axis=1)
    if not huber:
        return np.ones(len(chi2)), chi2
    delta = np.where(stereo, np.sqrt(CHI2_STEREO), np.sqrt(CHI2_MONO))
    e = np.sqrt(chi2)
    return np.where(e > delta, delta / np.maximum(e, 1e-12), 1.0), chi2


def _cost(rw: np.ndarray, stereo: np.ndarray, inl: np.ndarray) -> float:
    """Huber cost of the inlier observations."""
    chi2 = np.sum(rw * rw, axis=1)
    delta2 = np.where(stereo, CHI2_STEREO, CHI2_MONO)
    e = np.sqrt(chi2)
    rho = np.where(chi2 <= delta2, chi2, 2.0 * np.sqrt(delta2) * e - delta2)
    return float(np.sum(rho[inl]))


def _aggregator(index: np.ndarray, n: int) -> sparse.csr_matrix:
    """Sparse (n, O) matrix summing per-observation rows into their group (a fast np.add.at)."""
    return sparse.csr_matrix((np.ones(len(index)), (index, np.arange(len(index)))), shape=(n, len(index)))


def solve_bundle(
    prob: BundleProblem, camera: StereoCamera, iterations: int = 8, rounds: int = 2, lam: float = 1e-3,
    min_gain: float = 1e-3,
) -> BundleResult:
    """Levenberg-Marquardt on the window; after each round, observations with chi2 above the 95 % quantile are
    dropped (a point keeps its other observations). A round stops early once an accepted step lowers the cost by
    less than the fraction `min_gain`."""
    K, P, O = len(prob.poses), len(prob.points), len(prob.kf)
    poses, points = prob.poses.copy(), prob.points.copy()
    inl = np.ones(O, bool)
    free = np.flatnonzero(~prob.fixed)
    F = len(free)
    F6 = 6 * F
    # Free-keyframe slot of each observation (-1: fixed keyframe, no pose unknowns).
    free_slot = np.full(K, -1)
    free_slot[free] = np.arange(F)
    obs_free = free_slot[prob.kf]
    on_free = obs_free >= 0
    W = whitening(measurement_covariance(prob.sigma, prob.sigma_d, prob.stereo), prob.stereo)
    X, R = _camera_points(prob, poses, points)
    rw = _whitened_residuals(prob, X, camera, W)
    J = _jacobians(X, R, camera, W)
    cost_before = _cost(rw, prob.stereo, inl)
    cost = cost_before
    sum_kf, sum_pt = _aggregator(obs_free[on_free], F), _aggregator(prob.pt, P)
    eye3, eye6 = np.eye(3), np.eye(6)
    for _rnd in range(rounds):
        for _ in range(iterations):
            w, _ = _robust_weights(rw, prob.stereo, huber=True)
            w = w * inl
            # One batched product gives all per-observation blocks: [Jc Jp]^T [Jc Jp] and [Jc Jp]^T r.
            JT = np.swapaxes(J, 1, 2) * w[:, None, None]
            JJ = JT @ J
            Jr = np.einsum("oij,oj->oi", JT, rw)
            # (scipy's sparse product is fast on C-contiguous operands only, hence the copies of the slices.)
            Hcc = (sum_kf @ np.ascontiguousarray(JJ[on_free, :6, :6]).reshape(-1, 36)).reshape(F, 6, 6)
            Hpp = (sum_pt @ np.ascontiguousarray(JJ[:, 6:, 6:]).reshape(O, 9)).reshape(P, 3, 3)
            bc = (sum_kf @ np.ascontiguousarray(Jr[on_free, :6])).reshape(-1)
            bp = sum_pt @ np.ascontiguousarray(Jr[:, 6:])
            # Each point has at most one observation per keyframe: Wt[k, :, p, :] = Jc^T Jp of that observation,
            # laid out (6F, P, 3) so that the Schur products below are plain matrix products without copies.
            Wt = np.zeros((F, 6, P, 3))
            Wt[obs_free[on_free], :, prob.pt[on_free], :] = JJ[on_free, :6, 6:]
            Wt = Wt.reshape(F6, P, 3)
            Wf = Wt.reshape(F6, 3 * P)
            hpp_diag = np.einsum("pii->pi", Hpp)[:, :, None]
            hcc_diag = np.einsum("kii->ki", Hcc)[:, :, None]
            improved = converged = False
            for _attempt in range(4):
                # Marquardt damping, plus a tiny absolute term so points whose observations all became
                # outliers stay invertible (they then do not move).
                Hpp_inv = inverse_3x3(Hpp + eye3 * (lam * hpp_diag + 1e-6))
                Y = np.einsum("kpa,pab->kpb", Wt, Hpp_inv, optimize=True).reshape(F6, 3 * P)
                S = -(Y @ Wf.T)
                Hcc_d = Hcc + eye6 * (lam * hcc_diag + 1e-9)
                for k in range(F):  # a handful of 6x6 diagonal blocks
                    S[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] += Hcc_d[k]
                rhs = bc - Y @ bp.reshape(-1)
                try:
                    dx = np.linalg.solve(S, rhs)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dxp = np.einsum("pab,pb->pa", Hpp_inv, bp - (dx @ Wf).reshape(P, 3), optimize=True)
                dxc = np.zeros((K, 6))
                dxc[free] = dx.reshape(F, 6)
                new_poses = poses @ se3_exp(dxc)
                new_points = points + dxp
                # Trial steps need only the residuals; Jacobians are evaluated once a step is accepted.
                X_new, R_new = _camera_points(prob, new_poses, new_points)
                rw_new = _whitened_residuals(prob, X_new, camera, W)
                new_cost = _cost(rw_new, prob.stereo, inl)
                if new_cost < cost:
                    converged = cost - new_cost < min_gain * cost
                    poses, points, rw, cost = new_poses, new_points, rw_new, new_cost
                    J = _jacobians(X_new, R_new, camera, W)
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 10.0
            if not improved or converged:
                break
        _, chi2 = _robust_weights(rw, prob.stereo, huber=False)
        new_inl = chi2 <= np.where(prob.stereo, CHI2_STEREO, CHI2_MONO)
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        cost = _cost(rw, prob.stereo, inl)
        if not changed:
            break
    Jp = J[:, :, 6:]
    Hpp = (sum_pt @ (inl[:, None] * (np.swapaxes(Jp, 1, 2) @ Jp).reshape(O, 9))).reshape(P, 3, 3)  # contiguous
    return BundleResult(poses, points, Hpp, inl, cost_before, cost)
