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
from vslam.geometry.so3 import hat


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


def _linearise(prob: BundleProblem, poses: np.ndarray, points: np.ndarray, camera: StereoCamera, W: np.ndarray):
    """Whitened residuals (O, 3), pose Jacobians (O, 3, 6) and point Jacobians (O, 3, 3) of all observations, with
    square-root information W (O, 3, 3)."""
    T_c_w = se3_inverse(poses)  # the K keyframes, then gathered per observation
    R = T_c_w[prob.kf, :3, :3]
    X = np.einsum("oij,oj->oi", R, points[prob.pt]) + T_c_w[prob.kf, :3, 3]
    pred, Jproj = project_stereo_camera(X, camera)
    r = np.nan_to_num(prob.meas - pred)
    # X_c(T Exp(d)) = Exp(-d) X_c  ->  dX_c/d[w, v] = [ [X_c]x , -I ];  dX_c/dX_w = R_c_w
    Jc = np.concatenate([Jproj @ hat(X), -Jproj], axis=2)
    return np.einsum("oij,oj->oi", W, r), W @ Jc, W @ (Jproj @ R)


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
    prob: BundleProblem, camera: StereoCamera, iterations: int = 8, rounds: int = 2, lam: float = 1e-3
) -> BundleResult:
    """Levenberg-Marquardt on the window; after each round, observations with chi2 above the 95 % quantile are
    dropped (a point keeps its other observations)."""
    K, P, O = len(prob.poses), len(prob.points), len(prob.kf)
    poses, points = prob.poses.copy(), prob.points.copy()
    inl = np.ones(O, bool)
    free = np.flatnonzero(~prob.fixed)
    W = whitening(measurement_covariance(prob.sigma, prob.sigma_d, prob.stereo), prob.stereo)
    rw, Jc, Jp = _linearise(prob, poses, points, camera, W)
    cost_before = _cost(rw, prob.stereo, inl)
    cost = cost_before
    sum_kf, sum_pt = _aggregator(prob.kf, K), _aggregator(prob.pt, P)
    K6 = 6 * K
    for rnd in range(rounds):
        for _ in range(iterations):
            w, _ = _robust_weights(rw, prob.stereo, huber=True)
            w = w * inl
            # One batched product gives all per-observation blocks: [Jc Jp]^T [Jc Jp] and [Jc Jp]^T r.
            J = np.concatenate([Jc, Jp], axis=2)
            JT = np.swapaxes(J, 1, 2) * w[:, None, None]
            JJ = JT @ J
            Jr = (JT @ rw[:, :, None])[:, :, 0]
            Hcc = (sum_kf @ JJ[:, :6, :6].reshape(O, 36)).reshape(K, 6, 6)
            Hpp = (sum_pt @ JJ[:, 6:, 6:].reshape(O, 9)).reshape(P, 3, 3)
            bc = sum_kf @ Jr[:, :6]
            bp = sum_pt @ Jr[:, 6:]
            # Each point has at most one observation per keyframe: Wt[k, :, p, :] = Jc^T Jp of that observation,
            # laid out (6K, P, 3) so that the Schur products below are plain matrix products without copies.
            Wt = np.zeros((K, 6, P, 3))
            Wt[prob.kf, :, prob.pt, :] = JJ[:, :6, 6:]
            Wt = Wt.reshape(K6, P, 3)
            Wf = Wt.reshape(K6, 3 * P)
            improved = converged = False
            for _attempt in range(4):
                # Marquardt damping, plus a tiny absolute term so points whose observations all became
                # outliers stay invertible (they then do not move).
                Hpp_d = Hpp + np.eye(3) * (lam * np.einsum("pii->pi", Hpp)[:, :, None] + 1e-6)
                Hpp_inv = np.linalg.inv(Hpp_d)
                Y = (Wt[:, :, None, :] @ Hpp_inv[None])[:, :, 0, :]  # (6K, P, 3)
                S = -(Y.reshape(K6, 3 * P) @ Wf.T)
                Hcc_d = Hcc + np.eye(6) * (lam * np.einsum("kii->ki", Hcc)[:, :, None] + 1e-9)
                for k in range(K):
                    S[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] += Hcc_d[k]
                rhs = bc.reshape(-1) - Y.reshape(K6, 3 * P) @ bp.reshape(-1)
                fidx = (6 * free[:, None] + np.arange(6)).reshape(-1)
                try:
                    dx = np.linalg.solve(S[np.ix_(fidx, fidx)], rhs[fidx])
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dxc = np.zeros(K6)
                dxc[fidx] = dx
                dxp = np.einsum("pab,pb->pa", Hpp_inv, bp - (dxc @ Wf).reshape(P, 3))
                new_poses = poses @ se3_exp(dxc.reshape(K, 6))
                new_points = points + dxp
                rw_new, Jc_new, Jp_new = _linearise(prob, new_poses, new_points, camera, W)
                new_cost = _cost(rw_new, prob.stereo, inl)
                if new_cost < cost:
                    # Converged when an accepted step gains less than 0.1 % of the cost.
                    converged = cost - new_cost < 1e-3 * cost
                    poses, points, rw, Jc, Jp, cost = new_poses, new_points, rw_new, Jc_new, Jp_new, new_cost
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
    JpT = np.swapaxes(Jp, 1, 2)
    Hpp = (sum_pt @ (inl[:, None] * (JpT @ Jp).reshape(O, 9))).reshape(P, 3, 3)
    return BundleResult(poses, points, Hpp, inl, cost_before, cost)
