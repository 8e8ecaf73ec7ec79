"""Windowed bundle adjustment of the newest keyframes and the points they see: stereo reprojection error
(u_left, v, u_right), Huber kernel, Levenberg-Marquardt with the points eliminated by the Schur complement;
optionally with one disparity offset shared by every observation (the disparity-offset self-calibration).

Poses T_w_c are perturbed on the right, T Exp(delta), tangent order [rotation, translation]; points in world
coordinates (metres). The oldest keyframe of the window is held fixed (it anchors the gauge).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from vslam.tracking.motion import CHI2_MONO, CHI2_STEREO
from vslam.mapping.bundle_kernels import bundle_normal_equations, bundle_residuals
from vslam.tracking.whitened_stereo import stereo_whitening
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


def huber_cost(chi2: np.ndarray, delta2: np.ndarray, inl: np.ndarray) -> float:
    """Huber cost of the inlier observations from chi2 values (O,) and squared thresholds delta2 (O,)."""
    rho = np.where(chi2 <= delta2, chi2, 2.0 * np.sqrt(delta2 * chi2) - delta2)
    return float(np.sum(rho[inl]))


@numba.njit(cache=True, nogil=True)
def _damped_point_inverses(Hpp: np.ndarray, lam: float, eps: float, Wf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses (P, 3, 3) of the point blocks Hpp + diag(lam diag(Hpp) + eps) (adjugate, upper triangle, as
    batched_3x3.inverse_sym_3x3) and Y = Wf Hpp^-1 (C, 3P)."""
    P = Hpp.shape[0]
    C = Wf.shape[0]
    inv = np.empty((P, 3, 3))
    Y = np.empty((C, 3 * P))
    for p in range(P):
        a = Hpp[p, 0, 0] + (lam * Hpp[p, 0, 0] + eps)
        b, c = Hpp[p, 0, 1], Hpp[p, 0, 2]
        d = Hpp[p, 1, 1] + (lam * Hpp[p, 1, 1] + eps)
        e = Hpp[p, 1, 2]
        f = Hpp[p, 2, 2] + (lam * Hpp[p, 2, 2] + eps)
        A, B, Cc = d * f - e * e, c * e - b * f, b * e - c * d
        D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
        s = 1.0 / (a * A + b * B + c * Cc)
        inv[p, 0, 0], inv[p, 0, 1], inv[p, 0, 2] = A * s, B * s, Cc * s
        inv[p, 1, 0], inv[p, 1, 1], inv[p, 1, 2] = B * s, D * s, E * s
        inv[p, 2, 0], inv[p, 2, 1], inv[p, 2, 2] = Cc * s, E * s, F * s
        for k in range(C):
            w0, w1, w2 = Wf[k, 3 * p], Wf[k, 3 * p + 1], Wf[k, 3 * p + 2]
            for j in range(3):
                Y[k, 3 * p + j] = w0 * inv[p, 0, j] + w1 * inv[p, 1, j] + w2 * inv[p, 2, j]
    return inv, Y


def _reduced_camera_system(
    Hcc: np.ndarray, Wf: np.ndarray, Hpp: np.ndarray, lam: float = 0.0, eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """With the point blocks damped to Hpp + diag(lam diag(Hpp) + eps) (P, 3, 3): their inverses (P, 3, 3),
    Y = Wf Hpp^-1 (C, 3P) and the Schur complement S = Hcc - Y Wf^T (C, C)."""
    Hpp_inv, Y = _damped_point_inverses(Hpp, float(lam), float(eps), Wf)
    return Hpp_inv, Y, Hcc - Y @ Wf.T


def _whitened_observations(
    prob: BundleProblem, camera: StereoCamera, order: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Measurements (3, O) px (u_r = 0 where not stereo) and W's upper entries (6, O) of the observations of
    `prob` taken in the order `order` (O,)."""
    stereo = prob.stereo[order]
    meas = np.ascontiguousarray(prob.meas[order].T, dtype=np.float64)
    meas[2] = np.where(stereo, meas[2], 0.0)  # no u_r where W does not weigh it (nan for mono)
    sigma_d = np.broadcast_to(prob.sigma_d, (len(prob.kf),))[order]
    return meas, stereo_whitening(prob.sigma[order], sigma_d, stereo, camera)


def observation_chi2(
    prob: BundleProblem, camera: StereoCamera, poses: np.ndarray, points: np.ndarray, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Whitened chi2 (O,) and camera-frame depth z (O,) m of each observation of `prob` at poses T_w_c (K, 4, 4)
    and world points (P, 3) m, with a disparity offset (px) the measurements lack."""
    order = np.arange(len(prob.kf))
    meas, W = _whitened_observations(prob, camera, order)
    X, _, chi2 = bundle_residuals(se3_inverse(poses), prob.kf, points, prob.pt, meas, W, camera, offset)
    return chi2, X[2]


def pose_information(prob: BundleProblem, res: BundleResult, camera: StereoCamera) -> np.ndarray:
    """Information (6F, 6F) of the F free keyframes' poses (in keyframe order, each [rotation, translation], right
    perturbation of T_w_c) marginalised over the points: the undamped Schur complement of the Huber-weighted
    inlier normal equations at the solution, in units of the problem's sigmas (so calibrated when they are)."""
    order = np.arange(len(prob.kf))
    meas, W = _whitened_observations(prob, camera, order)
    T_c_w = se3_inverse(res.poses)
    X, rw, chi2 = bundle_residuals(T_c_w, prob.kf, res.points, prob.pt, meas, W, camera, res.offset)
    delta = np.sqrt(np.where(prob.stereo, CHI2_STEREO, CHI2_MONO))
    free_slot = np.full(len(prob.poses), -1)
    free_slot[~prob.fixed] = np.arange(int(np.sum(~prob.fixed)))
    w = _robust_weights(chi2, delta) * res.inliers
    Hcc, _, Wf, Hpp, _ = bundle_normal_equations(X, rw, W, T_c_w[:, :3, :3], prob.kf, free_slot, prob.pt, w,
                                                 len(prob.points), False, camera)
    S = _reduced_camera_system(Hcc, Wf, Hpp, 0.0, 1e-9)[2]
    return 0.5 * (S + S.T)


def solve_bundle(
    prob: BundleProblem, camera: StereoCamera, iterations: int = 8, rounds: int = 2, lam: float = 1e-3,
    min_gain: float = 1e-3,
) -> BundleResult:
    """Levenberg-Marquardt on the window; after each round, observations with chi2 above the 95 % quantile are
    dropped (a point keeps its other observations). A round stops early once an accepted step lowers the cost by
    less than the fraction `min_gain`."""
    K, P, O = len(prob.poses), len(prob.points), len(prob.kf)
    poses, points = prob.poses.copy(), prob.points.copy()
    # Observations sorted by keyframe, those of free keyframes first (memory order of the compiled passes of
    # bundle_kernels.bundle_residuals / bundle_normal_equations); per-observation quantities are stored one
    # contiguous row per component (3, O), (6, O).
    key = prob.fixed[prob.kf] * K + prob.kf
    order = np.argsort(key, kind="stable")
    kf, pt, stereo = prob.kf[order], prob.pt[order], prob.stereo[order]
    meas, W = _whitened_observations(prob, camera, order)
    inl = np.ones(O, bool)
    free = np.flatnonzero(~prob.fixed)
    F = len(free)
    F6 = 6 * F
    # Free-keyframe slot of each keyframe (-1: fixed, no pose unknowns).
    free_slot = np.full(K, -1)
    free_slot[free] = np.arange(F)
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
    X, rw, chi2 = bundle_residuals(T_c_w, kf, points, pt, meas, W, camera, offset)
    R_c_w = T_c_w[:, :3, :3]
    cost_before = huber_cost(chi2, delta2, inl) + prior_terms(offset)[2]
    cost = cost_before
    for _rnd in range(rounds):
        for _ in range(iterations):
            w = _robust_weights(chi2, delta) * inl
            Hcc, bc, Wf, Hpp, bp = bundle_normal_equations(X, rw, W, R_c_w, kf, free_slot, pt, w, P, with_offset,
                                                           camera)
            if with_offset:
                h, g, _ = prior_terms(offset)
                Hcc[-1, -1] += h
                bc[-1] += g
            hcc_diag = np.diag(Hcc)
            improved = converged = False
            for _attempt in range(4):
                # Marquardt damping, plus a tiny absolute term so points whose observations all became
                # outliers stay invertible (they then do not move).
                Hpp_inv, Y, S = _reduced_camera_system(Hcc + np.diag(lam * hcc_diag + 1e-9), Wf, Hpp, lam, 1e-6)
                rhs = bc - Y @ bp.reshape(-1)
                try:
                    dx = np.linalg.solve(S, rhs)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                v = bp - (dx @ Wf).reshape(P, 3)
                dxp = Hpp_inv[:, :, 0] * v[:, :1] + Hpp_inv[:, :, 1] * v[:, 1:2] + Hpp_inv[:, :, 2] * v[:, 2:]
                dxc = np.zeros((K, 6))
                dxc[free] = dx[:F6].reshape(F, 6)
                new_poses = poses @ se3_exp(dxc)
                new_points = points + dxp
                new_offset = offset + dx[-1] if with_offset else 0.0
                # Trial steps need only the residuals; Jacobians are evaluated once a step is accepted.
                T_c_w = se3_inverse(new_poses)
                X_new, rw_new, chi2_new = bundle_residuals(T_c_w, kf, new_points, pt, meas, W, camera, new_offset)
                new_cost = huber_cost(chi2_new, delta2, inl) + prior_terms(new_offset)[2]
                if new_cost < cost:
                    converged = cost - new_cost < min_gain * cost
                    poses, points, offset, chi2, cost = new_poses, new_points, new_offset, chi2_new, new_cost
                    X, rw, R_c_w = X_new, rw_new, T_c_w[:, :3, :3]
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 10.0
            if not improved or converged:
                break
        new_inl = chi2 <= delta2
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        cost = huber_cost(chi2, delta2, inl) + prior_terms(offset)[2]
        if not changed:
            break
    Hpp = bundle_normal_equations(X, rw, W, R_c_w, kf, free_slot, pt, inl, P, False, camera)[3]
    offset_sigma, reduced_chi2 = float("inf"), float("nan")
    if with_offset:
        def system(w: np.ndarray) -> tuple[np.ndarray, ...]:
            """Normal equations with the offset at the solution, observation weights w (O,)."""
            return bundle_normal_equations(X, rw, W, R_c_w, kf, free_slot, pt, w, P, True, camera)

        offset_sigma, reduced_chi2 = _offset_marginal(system, chi2, delta, inl, stereo, P, prior_terms(offset)[0])
    inliers = np.empty(O, bool)
    inliers[order] = inl
    return BundleResult(poses, points, Hpp, inliers, cost_before, cost, offset, offset_sigma, reduced_chi2)


def _offset_marginal(
    system: Callable[[np.ndarray], tuple[np.ndarray, ...]], chi2: np.ndarray, delta: np.ndarray, inl: np.ndarray,
    stereo: np.ndarray, P: int, prior_information: float,
) -> tuple[float, float]:
    """The offset's marginal 1-sigma (px, inf when singular) from the undamped reduced Hessian at the solution, and
    the reduced chi2 of the inliers (Huber-weighted, over the residuals minus the unknowns); `system(w)` gives the
    normal equations (Hcc, bc, Wf, Hpp, bp) with observation weights w (O,)."""
    w = _robust_weights(chi2, delta) * inl
    Hcc, _, Wf, Hpp, _ = system(w)
    Hcc[-1, -1] += prior_information
    _, _, S = _reduced_camera_system(Hcc, Wf, Hpp, 0.0, 1e-9)
    n_res = int(np.sum(np.where(stereo, 3, 2)[inl]))
    dof = max(n_res - 3 * P - len(Hcc), 1)
    reduced_chi2 = float(np.sum((w * chi2)[inl]) / dof)
    try:
        var = float(np.linalg.inv(S)[-1, -1])
    except np.linalg.LinAlgError:
        return float("inf"), reduced_chi2
    return (float(np.sqrt(var)) if np.isfinite(var) and var > 0 else float("inf")), reduced_chi2
