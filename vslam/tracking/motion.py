"""Camera motion from 3-D map points and their stereo observations: PnP RANSAC, then a robust motion-only
Gauss-Newton refinement of the stereo reprojection error (u_left, v, u_right) with the 6x6 Hessian kept.

Tangent order [rotation, translation]; the pose T_w_c is perturbed on the right, T_w_c Exp(delta), so the
Hessian is the information of the pose relative to the (fixed) map frame in that tangent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vslam.geometry.batched_3x3 import cholesky_upper_3x3, inverse_sym_3x3
from vslam.params import MotionParams
from vslam.tracking.whitened_stereo import pose_normal_equations, stereo_whitening
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import make_pose, se3_exp, se3_inverse

CHI2_STEREO = 7.815  # chi-square 95 % quantile, 3 dof
CHI2_MONO = 5.991  # 2 dof


@dataclass
class PoseEstimate:
    """Refined pose T_w_c, Hessian (6x6, whitened, [rot, trans] tangent), inlier mask over the input points,
    and the mean chi2 of the inliers."""

    pose: np.ndarray
    hessian: np.ndarray
    inliers: np.ndarray
    mean_chi2: float


def ransac_order(n: int, seed: int | Sequence[int]) -> np.ndarray:
    """The order (n,) in which RANSAC is given n correspondences for `seed` (an int or a sequence of ints, e.g.
    (run seed, frame index)): as given for seed 0, else a permutation drawn from it. OpenCV's solvePnPRansac samples
    with an RNG of its own seeded to one constant at every call (cv2.setRNGSeed does not reach it), so its sample
    sequence is chosen through the correspondences' order."""
    if np.all(np.asarray(seed) == 0):
        return np.arange(n)
    entropy = [int(x) % (1 << 63) for x in np.atleast_1d(np.asarray(seed, dtype=np.int64))]  # negative seeds too
    return np.random.default_rng(entropy).permutation(n)


def pnp_ransac(
    pos_w: np.ndarray, uv: np.ndarray, camera: StereoCamera, T_w_c_guess: np.ndarray, params: MotionParams,
    seed: int | Sequence[int] = 0,
) -> tuple[np.ndarray | None, np.ndarray]:
    """PnP inside RANSAC (OpenCV) on world points (M, 3) and left pixels (M, 2): pose T_w_c (None on failure) and
    inlier mask (M,); RANSAC's samples depend on `seed` (see ransac_order; 0: OpenCV's own sequence)."""
    inl = np.zeros(len(pos_w), bool)
    if len(pos_w) < 6:
        return None, inl
    order = ransac_order(len(pos_w), seed)
    pos_w, uv = pos_w[order], uv[order]
    T_c_w = se3_inverse(T_w_c_guess)
    rvec0, _ = cv2.Rodrigues(T_c_w[:3, :3])
    ok, rvec, tvec, idx = cv2.solvePnPRansac(
        pos_w.astype(np.float64), uv.astype(np.float64), camera.K, None,
        rvec=rvec0.copy(), tvec=T_c_w[:3, 3].reshape(3, 1).copy(), useExtrinsicGuess=False,
        iterationsCount=params.ransac_iterations, reprojectionError=params.ransac_reproj_px,
        confidence=params.ransac_confidence, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or idx is None:
        return None, inl
    inl[order[idx.ravel()]] = True
    R, _ = cv2.Rodrigues(rvec)
    return se3_inverse(make_pose(R, tvec.ravel())), inl


def measurement_covariance(sigma_px: np.ndarray, sigma_d: np.ndarray | float, stereo: np.ndarray) -> np.ndarray:
    """Covariances (M, 3, 3) in px^2 of (u_left, v, u_right): u_right = u_left - d shares u_left's keypoint noise
    sigma_px (M,) and adds the (sub-pixel refined, smaller) disparity noise sigma_d; no u_right where not stereo."""
    s2 = np.asarray(sigma_px, dtype=np.float64) ** 2
    d2 = np.broadcast_to(np.asarray(sigma_d, dtype=np.float64) ** 2, s2.shape)
    S = np.zeros((len(s2), 3, 3))
    S[:, 0, 0] = S[:, 1, 1] = s2
    S[:, 0, 2] = S[:, 2, 0] = np.where(stereo, s2, 0.0)
    S[:, 2, 2] = np.where(stereo, s2 + d2, 1.0)
    return S


def whitening(
    S: np.ndarray, stereo: np.ndarray, Jp: np.ndarray | None = None, point_cov_c: np.ndarray | None = None
) -> np.ndarray:
    """Square-root information matrices W (M, 3, 3), W^T W = S^-1, of the (u_l, v, u_r) residuals with measurement
    covariance S (M, 3, 3), widened by the map point's camera-frame covariance (M, 3, 3) projected by Jp (M, 3, 3)
    when given; u_r gets no weight where `stereo` is False (mono or far observation)."""
    S = S.copy()
    if point_cov_c is not None:
        S = S + Jp @ point_cov_c @ np.swapaxes(Jp, 1, 2)
    S[~stereo, 2, :] = 0.0
    S[~stereo, :, 2] = 0.0
    S[~stereo, 2, 2] = 1.0
    info = inverse_sym_3x3(S)
    info[~stereo, 2, :] = 0.0
    info[~stereo, :, 2] = 0.0
    # Cholesky of the information (with a unit placeholder for a dropped u_r row, zeroed again below).
    info[~stereo, 2, 2] = 1.0
    W = cholesky_upper_3x3(info)
    W[~stereo, 2, :] = 0.0
    return W


MIN_DEPTH_M = 0.1  # refinement: points nearer than this (or behind) the camera are not used


def refine_pose(
    T_w_c: np.ndarray, pos_w: np.ndarray, meas: np.ndarray, stereo: np.ndarray, sigma_px: np.ndarray,
    sigma_d: float, camera: StereoCamera, params: MotionParams, point_cov_w: np.ndarray | None = None,
    initial_inliers: np.ndarray | None = None,
) -> PoseEstimate:
    """Motion-only refinement of T_w_c over points (M, 3) with measurements (M, 3) (u_l, v, u_r): Huber-weighted
    Gauss-Newton, ORB-SLAM's rounds of chi2 outlier re-classification (the last round without the kernel),
    stereo residuals where `stereo` (M,) is set and (u_l, v) only elsewhere, keypoint noise sigma_px (M,) and
    disparity noise sigma_d (px); map-point covariances (world, M x 3 x 3) widen the residual noise when given."""
    m = len(pos_w)
    inl = np.ones(m, bool) if initial_inliers is None else initial_inliers.copy()
    dims = np.where(stereo, 3, 2)
    chi2_thr = np.where(stereo, CHI2_STEREO, CHI2_MONO)
    huber = np.where(stereo, params.huber_stereo, params.huber_mono)
    T = T_w_c.copy()
    # One contiguous row per component (see whitened_stereo); u_r = 0 where W gives it no weight (nan for mono).
    pts = np.ascontiguousarray(pos_w.T, dtype=np.float64)
    z_meas = np.ascontiguousarray(meas.T, dtype=np.float64)
    z_meas[2] = np.where(stereo, z_meas[2], 0.0)
    sigma_px = np.ascontiguousarray(sigma_px, dtype=np.float64)
    chi2 = np.zeros(m)
    W = np.zeros((6, m))
    unusable = np.zeros(m, bool)
    # Each linearisation is one compiled pass over the points (whitened_stereo.pose_normal_equations); the
    # whitening, which depends on the pose through the map points' projected covariances, is renewed once a round.
    for rnd in range(params.refine_rounds):
        robust = rnd < params.refine_rounds - 1
        for it in range(params.refine_iterations):
            T_c_w = se3_inverse(T)
            if it == 0:
                R_cw = T_c_w[:3, :3]
                X = pts.T @ R_cw.T + T_c_w[:3, 3]
                # A point at or behind the camera (after a long gap the prediction can be far off) has no usable
                # projection: it is no inlier, and its whitening is taken at MIN_DEPTH_M (finite, ignored).
                behind = X[:, 2] < MIN_DEPTH_M
                if behind.any():
                    inl &= ~behind
                    X[behind, 2] = MIN_DEPTH_M
                W = stereo_whitening(sigma_px, sigma_d, stereo, camera, X.T, R_cw, point_cov_w)
                # An observation whose whitening is not finite (a map point covariance so large against the pixel
                # noise that even the factorisation of S breaks down) carries no information: it is no inlier
                # and must not turn the pose into NaN.
                unusable = ~np.isfinite(W).all(axis=0)
                if unusable.any():
                    W[:, unusable] = 0.0
                    inl &= ~unusable
            if inl.sum() < 3:
                break
            Hg, _, _ = pose_normal_equations(T_c_w, pts, z_meas, W, camera, huber, robust, inl)
            try:
                delta = np.linalg.solve(Hg[:, :6] + 1e-9 * np.eye(6), Hg[:, 6])
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(delta)):
                break
            T = T @ se3_exp(delta)
            # Gauss-Newton converges quadratically here (steps 4e-2, 2e-4, 3e-7, ... on KITTI): after a step below
            # converged_step the pose is within ~converged_step^2 of the optimum.
            if np.linalg.norm(delta) < params.converged_step:
                break
        _, chi2, z = pose_normal_equations(se3_inverse(T), pts, z_meas, W, camera, huber, False, np.zeros(m))
        inl = (chi2 <= chi2_thr) & (z > 0) & ~unusable
    Hg, _, _ = pose_normal_equations(se3_inverse(T), pts, z_meas, W, camera, huber, False, inl)
    H = Hg[:, :6]
    mean_chi2 = float(np.mean(chi2[inl] / dims[inl])) if inl.any() else float("inf")
    return PoseEstimate(T, H, inl, mean_chi2)
