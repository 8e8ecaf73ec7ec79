"""Windowed bundle adjustment of the newest keyframes and the points they see: stereo reprojection error
(u_left, v, u_right), Huber kernel, Levenberg-Marquardt with the points eliminated by the Schur complement;
optionally with one disparity offset shared by every observation (the disparity-offset self-calibration).

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in world
coordinates (metres). The oldest keyframe of the window is held fixed (it anchors the gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from vslam.frontend.batched_3x3 import inverse_sym_3x3
from vslam.frontend.motion import CHI2_MONO, CHI2_STEREO, measurement_covariance, whitening
from vslam.frontend.whitened_stereo import (
    OFFSET,
    POINT,
    POSE,
    RESIDUAL,
    camera_points,
    chi2_values,
    residual_jacobians,
    upper_entries,
    whitened_residuals,
)
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp, se3_inverse


@dataclass
class BundleProblem:
    """Observations of a window: keyframe slot (O,), point slot (O,), measurement (O, 3) with nan u_right for mono,
    stereo flag (O,), keypoint sigma (O,) px, disparity sigma (px; one, or one per observation (O,)); initial poses
    (K, 4, 4) and points (P, 3); `fixed` (K,) bool. With `offset` (px) set, a disparity offset the measurements
    lack (measured d = fx b / z - offset) is estimated too, from that start, with an optional Gaussian prior
    (mean, sigma) px."""

    kf: np.ndarray
    pt: np.ndarray
    meas: np.ndarray
    stereo: np.ndarray
    sigma: np.ndarray
    sigma_d: float | np.ndarray
    poses: np.ndarray
    points: np.ndarray
    fixed: np.ndarray
    offset: float | None = None
    offset_prior: tuple[float, float] | None = None


@dataclass
class BundleResult:
    """Refined poses (K, 4, 4), points (P, 3), point information matrices (P, 3, 3), inlier mask (O,), and the
    total cost before and after (sum of Huber-weighted whitened squared errors, plus the offset prior's). When the
    offset was estimated: its value, its marginal 1-sigma from the reduced Hessian at the solution (px, inf when
    singular), and the reduced chi2 of the inliers."""

    poses: np.ndarray
    points: np.ndarray
    point_info: np.ndarray
    inliers: np.ndarray
    cost_before: float
    cost_after: float
    offset: float = 0.0
    offset_sigma: float = float("inf")
    reduced_chi2: float = float("nan")


def _robust_weights(chi2: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Per-observation Huber weights (O,) of chi2 values (O,) with thresholds delta (O,) on sqrt(chi2)."""
    e = np.sqrt(chi2)
    return np.where(e > delta, delta / np.maximum(e, 1e-12), 1.0)


def _cost(chi2: np.ndarray, delta2: np.ndarray, inl: np.ndarray) -> float:
    """Huber cost of the inlier observations from chi2 values (O,) and squared thresholds delta2 (O,)."""
    rho = np.where(chi2 <= delta2, chi2, 2.0 * np.sqrt(delta2 * chi2) - delta2)
    return float(np.sum(rho[inl]))


# In the (3, 5) per-observation product Jp^T [rw | offset | Jp]: where the gradient, the point-offset coupling
# and the 3x3 block entries sit.
_GRAD = np.array([0, 5, 10])
_OFFSET = np.array([1, 6, 11])
_BLOCK = np.array([2, 3, 4, 7, 8, 9, 12, 13, 14])


def _point_blocks(
    J: np.ndarray, Jw: np.ndarray, sum_pt: sparse.csr_matrix
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point the normal-equation block sum_o w Jp^T Jp (P, 3, 3), the gradient sum_o w Jp^T rw (P, 3) and the
    coupling with the offset sum_o w Jp^T J_offset (P, 3), from J (3, 11, O) and its weighted copy Jw (see
    residual_jacobians)."""
    per_obs = np.einsum("qin,qjn->ijn", Jw[:, POINT], J[:, RESIDUAL:]).reshape(15, -1)
    acc = sum_pt @ per_obs.T
    return acc[:, _BLOCK].reshape(-1, 3, 3), acc[:, _GRAD], acc[:, _OFFSET]


def _normal_equations(
    J: np.ndarray, Jw: np.ndarray, free_blocks: list[slice], n_free: int, wt_flat: np.ndarray, P: int,
    sum_pt: sparse.csr_matrix, with_offset: bool,
) -> tuple[np.ndarray, ...]:
    """Camera unknowns c = [6 per free keyframe (+ the offset)]: Hcc (C, C), bc (C,), the coupling Wf (C, 3P) with
    the points, and per point Hpp (P, 3, 3), bp (P, 3)."""
    F6 = 6 * len(free_blocks)
    C = F6 + int(with_offset)
    Hcc = np.zeros((C, C))
    bc = np.empty(C)
    for k, sl in enumerate(free_blocks):
        # A keyframe's 6x6 block, gradient and offset coupling: one (6, 3n) x (3n, 8) product over its rows.
        Hb = np.tensordot(Jw[:, POSE, sl], J[:, : OFFSET + 1, sl], axes=([0, 2], [0, 2]))
        b = slice(6 * k, 6 * k + 6)
        Hcc[b, b], bc[b] = Hb[:, :6], Hb[:, RESIDUAL]
        if with_offset:
            Hcc[b, -1] = Hcc[-1, b] = Hb[:, OFFSET]
    Hcp = np.einsum("qin,qjn->ijn", Jw[:, POSE, :n_free], J[:, POINT, :n_free])
    Hpp, bp, hpo = _point_blocks(J, Jw, sum_pt)
    # Each point has at most one observation per keyframe: row 6k+i, column 3p+j of Wf is that observation's
    # Jc^T Jp, so that the Schur products below are plain matrix products.
    Wf = np.zeros(C * 3 * P)
    Wf[wt_flat] = Hcp.reshape(-1)
    Wf = Wf.reshape(C, 3 * P)
    if with_offset:
        Hcc[-1, -1] = float(np.sum(Jw[:, OFFSET] * J[:, OFFSET]))
        bc[-1] = float(np.sum(Jw[:, OFFSET] * J[:, RESIDUAL]))
        Wf[-1] = hpo.reshape(-1)
    return Hcc, bc, Wf, Hpp, bp


def _reduced_camera_system(
    Hcc: np.ndarray, Wf: np.ndarray, Hpp_inv: np.ndarray, P: int
) -> tuple[np.ndarray, np.ndarray]:
    """Y = Wf Hpp^-1 (C, 3P) and the Schur complement S = Hcc - Y Wf^T (C, C)."""
    C = len(Hcc)
    Y = np.einsum("kpa,pab->kpb", Wf.reshape(C, P, 3), Hpp_inv, optimize=True).reshape(C, 3 * P)
    return Y, Hcc - Y @ Wf.T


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
    # (plain products per keyframe) and the pose unknowns touch only the leading n_free observations. Per-
    # observation quantities are stored one contiguous row per component (3, O), (3, 11, O): the element-wise
    # passes then run over long unit-stride rows.
    key = prob.fixed[prob.kf] * K + prob.kf
    order = np.argsort(key, kind="stable")
    kf, pt, stereo = prob.kf[order], prob.pt[order], prob.stereo[order]
    meas = np.ascontiguousarray(prob.meas[order].T)
    meas[2] = np.where(stereo, meas[2], 0.0)  # no u_r where W does not weigh it (nan for mono)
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
    obs_free = free_slot[kf[:n_free]]
    free_blocks = [blocks[k] for k in free]
    # Flat positions in the (F, 6, P, 3) Schur block layout of each free observation's 6x3 block Jc^T Jp, in the
    # (6, 3, n_free) order in which those blocks are computed.
    i6, j3 = np.arange(6)[:, None, None], np.arange(3)[None, :, None]
    wt_flat = (((obs_free[None, None, :] * 6 + i6) * P + pt[None, None, :n_free]) * 3 + j3).reshape(-1)
    sigma_d = np.broadcast_to(prob.sigma_d, (O,))[order]
    W = upper_entries(whitening(measurement_covariance(prob.sigma[order], sigma_d, stereo), stereo))
    delta2 = np.where(stereo, CHI2_STEREO, CHI2_MONO)
    delta = np.sqrt(delta2)
    with_offset = prob.offset is not None
    offset = float(prob.offset) if with_offset else 0.0
    prior = prob.offset_prior if with_offset else None

    def prior_terms(value: float) -> tuple[float, float, float]:
        """(information, gradient, cost) of the offset prior at `value`."""
        if prior is None:
            return 0.0, 0.0, 0.0
        mu, s = prior
        return 1.0 / s**2, (mu - value) / s**2, (mu - value) ** 2 / s**2

    T_c_w = se3_inverse(poses)
    X = camera_points(blocks, T_c_w, points.T[:, pt])
    rw = whitened_residuals(meas, X, camera, W, offset)
    chi2 = chi2_values(rw)
    J = residual_jacobians(X, T_c_w[:, :3, :3], blocks, camera, W, rw)
    cost_before = _cost(chi2, delta2, inl) + prior_terms(offset)[2]
    cost = cost_before
    sum_pt = _aggregator(pt, P)
    eye3 = np.eye(3)
    for _rnd in range(rounds):
        for _ in range(iterations):
            w = _robust_weights(chi2, delta) * inl
            Hcc, bc, Wf, Hpp, bp = _normal_equations(J, J * w, free_blocks, n_free, wt_flat, P, sum_pt, with_offset)
            if with_offset:
                h, g, _ = prior_terms(offset)
                Hcc[-1, -1] += h
                bc[-1] += g
            hpp_diag = np.einsum("pii->pi", Hpp)[:, :, None]
            hcc_diag = np.diag(Hcc)
            improved = converged = False
            for _attempt in range(4):
                # Marquardt damping, plus a tiny absolute term so points whose observations all became
                # outliers stay invertible (they then do not move).
                Hpp_inv = inverse_sym_3x3(Hpp + eye3 * (lam * hpp_diag + 1e-6))
                Y, S = _reduced_camera_system(Hcc + np.diag(lam * hcc_diag + 1e-9), Wf, Hpp_inv, P)
                rhs = bc - Y @ bp.reshape(-1)
                try:
                    dx = np.linalg.solve(S, rhs)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                dxp = np.einsum("pab,pb->pa", Hpp_inv, bp - (dx @ Wf).reshape(P, 3), optimize=True)
                dxc = np.zeros((K, 6))
                dxc[free] = dx[:F6].reshape(F, 6)
                new_poses = poses @ se3_exp(dxc)
                new_points = points + dxp
                new_offset = offset + dx[-1] if with_offset else 0.0
                # Trial steps need only the residuals; Jacobians are evaluated once a step is accepted.
                T_c_w = se3_inverse(new_poses)
                X_new = camera_points(blocks, T_c_w, new_points.T[:, pt])
                rw_new = whitened_residuals(meas, X_new, camera, W, new_offset)
                chi2_new = chi2_values(rw_new)
                new_cost = _cost(chi2_new, delta2, inl) + prior_terms(new_offset)[2]
                if new_cost < cost:
                    converged = cost - new_cost < min_gain * cost
                    poses, points, offset, chi2, cost = new_poses, new_points, new_offset, chi2_new, new_cost
                    J = residual_jacobians(X_new, T_c_w[:, :3, :3], blocks, camera, W, rw_new)
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 10.0
            if not improved or converged:
                break
        new_inl = chi2 <= delta2
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        cost = _cost(chi2, delta2, inl) + prior_terms(offset)[2]
        if not changed:
            break
    Hpp, _, _ = _point_blocks(J, J * inl, sum_pt)
    offset_sigma, reduced_chi2 = float("inf"), float("nan")
    if with_offset:
        offset_sigma, reduced_chi2 = _offset_marginal(J, chi2, delta, inl, stereo, free_blocks, n_free, wt_flat, P,
                                                      sum_pt, prior_terms(offset)[0])
    inliers = np.empty(O, bool)
    inliers[order] = inl
    return BundleResult(poses, points, Hpp, inliers, cost_before, cost, offset, offset_sigma, reduced_chi2)


def _offset_marginal(
    J: np.ndarray, chi2: np.ndarray, delta: np.ndarray, inl: np.ndarray, stereo: np.ndarray, free_blocks: list[slice],
    n_free: int, wt_flat: np.ndarray, P: int, sum_pt: sparse.csr_matrix, prior_information: float,
) -> tuple[float, float]:
    """The offset's marginal 1-sigma (px, inf when singular) from the undamped reduced Hessian at the solution, and
    the reduced chi2 of the inliers (Huber-weighted, over the residuals minus the unknowns)."""
    w = _robust_weights(chi2, delta) * inl
    Hcc, _, Wf, Hpp, _ = _normal_equations(J, J * w, free_blocks, n_free, wt_flat, P, sum_pt, True)
    Hcc[-1, -1] += prior_information
    _, S = _reduced_camera_system(Hcc, Wf, inverse_sym_3x3(Hpp + np.eye(3) * 1e-9), P)
    n_res = int(np.sum(np.where(stereo, 3, 2)[inl]))
    dof = max(n_res - 3 * P - len(Hcc), 1)
    reduced_chi2 = float(np.sum((w * chi2)[inl]) / dof)
    try:
        var = float(np.linalg.inv(S)[-1, -1])
    except np.linalg.LinAlgError:
        return float("inf"), reduced_chi2
    return (float(np.sqrt(var)) if np.isfinite(var) and var > 0 else float("inf")), reduced_chi2
