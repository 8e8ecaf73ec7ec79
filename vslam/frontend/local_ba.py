"""Windowed bundle adjustment of the newest keyframes and the points they see: stereo reprojection error
(u_left, v, u_right), Huber kernel, Levenberg-Marquardt with the points eliminated by the Schur complement.

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in world
coordinates (metres). The oldest keyframe of the window is held fixed (it anchors the gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from vslam.frontend.batched_3x3 import inverse_sym_3x3
from vslam.frontend.motion import CHI2_MONO, CHI2_STEREO, measurement_covariance, whitening
from vslam.geometry.camera import StereoCamera, pose_jacobian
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


def _camera_points(
    blocks: list[slice], poses: np.ndarray, points_obs: np.ndarray
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Camera-frame points (O, 3) of observations sorted by keyframe (`blocks[k]` is keyframe k's run), from the
    observed world points (O, 3); and the rotations R_c_w (K, 3, 3)."""
    T_c_w = se3_inverse(poses)
    X = np.empty_like(points_obs)
    for k, sl in enumerate(blocks):  # K keyframes: one small matrix product each
        X[sl] = points_obs[sl] @ T_c_w[k, :3, :3].T + T_c_w[k, :3, 3]
    return X, T_c_w[:, :3, :3]


def _whitened_residuals(meas: np.ndarray, X: np.ndarray, camera: StereoCamera, W: np.ndarray) -> np.ndarray:
    """Whitened residuals (O, 3) of camera-frame points X (O, 3): W (meas - predicted (u_l, v, u_r))."""
    z = np.maximum(X[:, 2], 1e-6)
    u = camera.fx * X[:, 0] / z + camera.cx
    r = np.nan_to_num(meas - np.stack([u, camera.fy * X[:, 1] / z + camera.cy, u - camera.bf / z], axis=1))
    return np.einsum("oij,oj->oi", W, r)


def _jacobians(
    X: np.ndarray, R: np.ndarray, blocks: list[slice], camera: StereoCamera, W: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Whitened Jacobians of observations sorted by keyframe: pose [rot, trans] (O, 3, 6), world point (O, 3, 3)."""
    # W @ Jproj with the projection Jacobian's six non-zeros written out (columns of d(u_l, v, u_r)/dX_c):
    # d/dx = (fx/z, 0, fx/z), d/dy = (0, fy/z, 0), d/dz = -(fx x, fy y, fx x - bf) / z^2.
    iz = 1.0 / np.maximum(X[:, 2], 1e-6)
    fxz, fyz = (camera.fx * iz)[:, None], (camera.fy * iz)[:, None]
    WJ = np.empty_like(W)
    WJ[:, :, 0] = (W[:, :, 0] + W[:, :, 2]) * fxz
    WJ[:, :, 1] = W[:, :, 1] * fyz
    WJ[:, :, 2] = (W[:, :, 2] * (camera.bf * iz)[:, None] - WJ[:, :, 0] * X[:, None, 0] - WJ[:, :, 1] * X[:, None, 1]) * iz[:, None]
    # X_c(T Exp(d)) = Exp(-d) X_c  ->  dX_c/d[w, v] = [ [X_c]x , -I ];  dX_c/dX_w = R_c_w.
    # Row a of WJ times [X]x is (a x X): a cross product instead of a batched 3x3 product.
    Jc = pose_jacobian(WJ, X)
    Jp = np.empty_like(WJ)
    for k, sl in enumerate(blocks):
        Jp[sl] = WJ[sl] @ R[k]
    return Jc, Jp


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
    # Observations sorted by keyframe, those of free keyframes first: each keyframe's are one contiguous run
    # (plain products per keyframe) and the pose unknowns touch only the leading n_free observations.
    key = prob.fixed[prob.kf] * K + prob.kf
    order = np.argsort(key, kind="stable")
    kf, pt, meas, stereo = prob.kf[order], prob.pt[order], prob.meas[order], prob.stereo[order]
    key_sorted = key[order]
    kf_key = prob.fixed * K + np.arange(K)
    lo, hi = np.searchsorted(key_sorted, kf_key, "left"), np.searchsorted(key_sorted, kf_key, "right")
    blocks = [slice(lo[k], hi[k]) for k in range(K)]
    n_free = int(np.searchsorted(key_sorted, K, "left"))
    inl = np.ones(O, bool)
    free = np.flatnonzero(~prob.fixed)
    F = len(free)
    F6 = 6 * F
    # Free-keyframe slot of each observation (-1: fixed keyframe, no pose unknowns).
    free_slot = np.full(K, -1)
    free_slot[free] = np.arange(F)
    obs_free = free_slot[kf]
    on_free = obs_free >= 0
    free_blocks = [blocks[k] for k in free]
    # Flat positions in the (F, 6, P, 3) Schur block layout of each free observation's 6x3 block Jc^T Jp.
    i6, j3 = np.arange(6)[None, :, None], np.arange(3)[None, None, :]
    wt_flat = (((obs_free[on_free, None, None] * 6 + i6) * P + pt[on_free, None, None]) * 3 + j3).reshape(-1)
    W = whitening(measurement_covariance(prob.sigma[order], prob.sigma_d, stereo), stereo)
    X, R = _camera_points(blocks, poses, points[pt])
    rw = _whitened_residuals(meas, X, camera, W)
    Jc, Jp = _jacobians(X, R, blocks, camera, W)
    cost_before = _cost(rw, stereo, inl)
    cost = cost_before
    sum_pt = _aggregator(pt, P)
    eye3, eye6 = np.eye(3), np.eye(6)
    for _rnd in range(rounds):
        for _ in range(iterations):
            w, _ = _robust_weights(rw, stereo, huber=True)
            w = w * inl
            # Per-observation normal-equation blocks, each product C-contiguous (scipy's sparse sums need that).
            JcT = np.swapaxes(Jc[:n_free], 1, 2) * w[:n_free, None, None]
            JpT = np.swapaxes(Jp, 1, 2) * w[:, None, None]
            # A keyframe's 6x6 block and gradient are one (6, 3n) x (3n, 6) product over its observations.
            Hcc = np.empty((F, 6, 6))
            bc = np.empty((F, 6))
            for k, sl in enumerate(free_blocks):
                A = JcT[sl].transpose(1, 0, 2).reshape(6, -1)
                Hcc[k] = A @ Jc[sl].reshape(-1, 6)
                bc[k] = A @ rw[sl].reshape(-1)
            bc = bc.reshape(-1)
            Hcp = JcT @ Jp[:n_free]
            Hpp = (sum_pt @ (JpT @ Jp).reshape(O, 9)).reshape(P, 3, 3)
            bp = sum_pt @ np.einsum("oij,oj->oi", JpT, rw)
            # Each point has at most one observation per keyframe: Wt[k, :, p, :] = Jc^T Jp of that observation,
            # laid out (6F, P, 3) so that the Schur products below are plain matrix products.
            Wf = np.zeros(F6 * 3 * P)
            Wf[wt_flat] = Hcp.reshape(-1)
            Wf = Wf.reshape(F6, 3 * P)
            Wt = Wf.reshape(F6, P, 3)
            hpp_diag = np.einsum("pii->pi", Hpp)[:, :, None]
            hcc_diag = np.einsum("kii->ki", Hcc)[:, :, None]
            improved = converged = False
            for _attempt in range(4):
                # Marquardt damping, plus a tiny absolute term so points whose observations all became
                # outliers stay invertible (they then do not move).
                Hpp_inv = inverse_sym_3x3(Hpp + eye3 * (lam * hpp_diag + 1e-6))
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
                X_new, R_new = _camera_points(blocks, new_poses, new_points[pt])
                rw_new = _whitened_residuals(meas, X_new, camera, W)
                new_cost = _cost(rw_new, stereo, inl)
                if new_cost < cost:
                    converged = cost - new_cost < min_gain * cost
                    poses, points, rw, cost = new_poses, new_points, rw_new, new_cost
                    Jc, Jp = _jacobians(X_new, R_new, blocks, camera, W)
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 10.0
            if not improved or converged:
                break
        _, chi2 = _robust_weights(rw, stereo, huber=False)
        new_inl = chi2 <= np.where(stereo, CHI2_STEREO, CHI2_MONO)
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        cost = _cost(rw, stereo, inl)
        if not changed:
            break
    Hpp = (sum_pt @ (inl[:, None] * (np.swapaxes(Jp, 1, 2) @ Jp).reshape(O, 9))).reshape(P, 3, 3)
    inliers = np.empty(O, bool)
    inliers[order] = inl
    return BundleResult(poses, points, Hpp, inliers, cost_before, cost)
