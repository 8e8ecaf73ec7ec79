"""PnP RANSAC and the robust stereo refinement on synthetic scenes with known poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.tracking.motion import (
    measurement_covariance,
    pnp_ransac,
    refine_pose,
    whitening,
)
from vslam.params import MotionParams
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp, se3_inverse, se3_log

CAM = StereoCamera(718.856, 718.856, 607.19, 185.22, 0.537, 1241, 376)
SIGMA_D = 0.35


def scene(rng, n=400, T_w_c=None):
    """World points seen by a camera at T_w_c, and their exact stereo measurements (u_l, v, u_r)."""
    T_w_c = np.eye(4) if T_w_c is None else T_w_c
    z = rng.uniform(4.0, 40.0, n)
    uv = np.column_stack([rng.uniform(0, CAM.width, n), rng.uniform(0, CAM.height, n)])
    X_c = CAM.backproject(uv, z)
    X_w = X_c @ T_w_c[:3, :3].T + T_w_c[:3, 3]
    return X_w, CAM.project_stereo(X_c)


def true_pose():
    return se3_exp(np.array([0.01, -0.03, 0.005, 0.2, -0.05, 1.1]))


def test_whitening_is_square_root_information():
    sigma = np.array([1.0, 1.2, 2.0])
    stereo = np.array([True, True, False])
    S = measurement_covariance(sigma, SIGMA_D, stereo)
    W = whitening(S, stereo)
    info = np.swapaxes(W, 1, 2) @ W
    np.testing.assert_allclose(info[:2], np.linalg.inv(S[:2]), atol=1e-12)
    # Disparity d = u_l - u_r has the small sigma_d: var(u_l - u_r) = sigma_d^2.
    a = np.array([1.0, 0.0, -1.0])
    assert a @ S[0] @ a == pytest.approx(SIGMA_D**2)
    # A mono observation gives u_r no weight and (u_l, v) their pixel weight.
    np.testing.assert_allclose(info[2], np.diag([1 / 4.0, 1 / 4.0, 0.0]), atol=1e-12)


def test_refine_recovers_pose_from_perturbed_start():
    rng = np.random.default_rng(1)
    T = true_pose()
    X, meas = scene(rng, 300, T)
    stereo = np.ones(len(X), bool)
    stereo[::3] = False
    meas[~stereo, 2] = np.nan
    T0 = T @ se3_exp(np.array([0.02, -0.01, 0.015, 0.3, 0.2, -0.4]))
    est = refine_pose(T0, X, meas, stereo, np.ones(len(X)), SIGMA_D, CAM, MotionParams())
    np.testing.assert_allclose(se3_log(se3_inverse(T) @ est.pose), 0.0, atol=1e-7)
    assert est.inliers.all()


def test_pnp_ransac_and_refinement_reject_outliers():
    rng = np.random.default_rng(2)
    T = true_pose()
    X, meas = scene(rng, 400, T)
    L = np.linalg.cholesky(measurement_covariance(np.full(len(X), 0.5), SIGMA_D, np.ones(len(X), bool)))
    meas += np.einsum("nij,nj->ni", L, rng.normal(size=meas.shape))  # the noise the refinement models
    bad = rng.random(len(X)) < 0.3
    meas[bad, :2] = np.column_stack([rng.uniform(0, CAM.width, bad.sum()), rng.uniform(0, CAM.height, bad.sum())])
    cv2.setRNGSeed(0)
    T_r, inl = pnp_ransac(X, meas[:, :2], CAM, np.eye(4), MotionParams())
    assert T_r is not None
    assert inl[~bad].mean() > 0.9 and inl[bad].mean() < 0.05
    est = refine_pose(T_r, X, meas, np.ones(len(X), bool), np.ones(len(X)) * 0.5, SIGMA_D, CAM, MotionParams(),
                      initial_inliers=inl)
    err = se3_log(se3_inverse(T) @ est.pose)
    assert np.degrees(np.linalg.norm(err[:3])) < 0.02
    assert np.linalg.norm(err[3:]) < 0.01
    assert est.inliers[bad].mean() < 0.02 and est.inliers[~bad].mean() > 0.95


def test_hessian_predicts_the_pose_covariance():
    """Monte Carlo oracle: the spread of the refined pose under pixel noise matches the inverse Hessian."""
    rng = np.random.default_rng(3)
    T = true_pose()
    X, exact = scene(rng, 150, T)
    n_px = np.ones(len(X)) * 1.0
    stereo = np.ones(len(X), bool)
    S = measurement_covariance(n_px, SIGMA_D, stereo)
    L = np.linalg.cholesky(S)
    errs, H = [], None
    params = MotionParams(huber_stereo=1e9, huber_mono=1e9)  # plain least squares for this check
    for _ in range(150):
        noisy = exact + np.einsum("nij,nj->ni", L, rng.normal(size=exact.shape))
        est = refine_pose(T, X, noisy, stereo, n_px, SIGMA_D, CAM, params)
        errs.append(se3_log(se3_inverse(T) @ est.pose))
        H = est.hessian
    C_emp = np.cov(np.array(errs).T)
    C_pred = np.linalg.inv(H)
    ratio = np.diag(C_emp) / np.diag(C_pred)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def _near_rank_one_covariances(rng, n: int, scale: float) -> np.ndarray:
    """Point covariances (n, 3, 3) m^2: 2e-4 m^2 isotropic plus `scale` m^2 along one random direction each."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.eye(3) * 2e-4 + scale * v[:, :, None] * v[:, None, :]


@pytest.mark.parametrize("scale", [1e-2, 1e3, 1e5, 1e7])
def test_compiled_whitening_holds_for_near_singular_point_covariances(scale):
    """W^T W S = I (S = pixel noise + the point covariance projected, built here in numpy) for point covariances
    huge along one direction: the closed-form adjugate inverse lost every digit from about 1e5 m^2 (W^T W S - I up
    to 1e2, or NaN); the factorisation from the last row up keeps them."""
    from vslam.tracking.whitened_stereo import stereo_whitening

    rng = np.random.default_rng(3)
    n = 200
    X_c = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-2, 2, n), rng.uniform(5, 40, n)])
    stereo = rng.random(n) < 0.7
    sigma = rng.uniform(1.0, 2.0, n)
    cov = _near_rank_one_covariances(rng, n, scale)
    W = stereo_whitening(sigma, SIGMA_D, stereo, CAM, X_c.T, np.eye(3), cov)
    assert np.isfinite(W).all()
    x, y, z = X_c.T
    J = np.zeros((n, 3, 3))
    J[:, 0, 0] = J[:, 2, 0] = CAM.fx / z
    J[:, 1, 1] = CAM.fy / z
    J[:, 0, 2] = -CAM.fx * x / z**2
    J[:, 1, 2] = -CAM.fy * y / z**2
    J[:, 2, 2] = -(CAM.fx * x - CAM.bf) / z**2
    S = measurement_covariance(sigma, SIGMA_D, stereo) + J @ cov @ np.swapaxes(J, 1, 2)
    Wm = np.zeros((n, 3, 3))
    Wm[:, 0, :] = W[0:3].T
    Wm[:, 1, 1:] = W[3:5].T
    Wm[:, 2, 2] = W[5]
    prod = np.swapaxes(Wm, 1, 2) @ Wm @ S
    tol = 1e-9 * max(1.0, scale)
    np.testing.assert_allclose(prod[stereo], np.broadcast_to(np.eye(3), prod[stereo].shape), atol=tol)
    # Mono: (u_l, v) whitened by the 2x2 block, u_r without weight.
    np.testing.assert_allclose(prod[~stereo][:, :2, :2], np.broadcast_to(np.eye(2), (int((~stereo).sum()), 2, 2)),
                               atol=tol)
    assert np.all(W[[2, 4, 5]][:, ~stereo] == 0.0)


def test_refine_survives_points_without_information():
    """A scene with exact measurements where a tenth of the map points carry a covariance of 1e7-1e9 m^2 along one
    direction (they say almost nothing): the refinement still finds the true pose, from a perturbed start."""
    rng = np.random.default_rng(4)
    T = true_pose()
    X, meas = scene(rng, 300, T)
    stereo = np.ones(len(X), bool)
    cov = np.tile(np.eye(3) * 1e-4, (len(X), 1, 1))
    bad = np.arange(0, len(X), 10)
    cov[bad] = _near_rank_one_covariances(rng, len(bad), 1e8)
    T0 = T @ se3_exp(np.array([0.01, -0.01, 0.01, 0.2, 0.1, -0.3]))
    est = refine_pose(T0, X, meas, stereo, np.ones(len(X)), SIGMA_D, CAM, MotionParams(), cov)
    assert np.isfinite(est.pose).all()
    np.testing.assert_allclose(se3_log(se3_inverse(T) @ est.pose), 0.0, atol=1e-6)
    assert est.inliers.sum() >= 0.9 * len(X)
