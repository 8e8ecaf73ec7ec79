"""The disparity noise measured from the windowed BA's residuals (mapping.disparity_noise) and the debias of a depth
fitted to several stereo views, against Monte-Carlo oracles with a known noise."""

from __future__ import annotations

import warnings

import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp, se3_inverse
from vslam.mapping.disparity_noise import (DisparityNoise, debias_points_along_rays, debiased_bundle_points,
                                           disparity_residuals, noise_variance_from_residuals)
from vslam.mapping.local_ba import BundleProblem, solve_bundle

CAM = StereoCamera(718.856, 718.856, 607.19, 185.22, 0.537, 1241, 376)


def _stereo_observations(rng: np.random.Generator, poses: np.ndarray, X: np.ndarray, sigma_px: float,
                         sigma_d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keyframe slot, point slot, stereo measurement (u_l, v, u_r)) of every point X (N, 3) in every keyframe
    T_w_c (K, 4, 4): pixel noise sigma_px on u_l and v, disparity noise sigma_d."""
    n = len(X)
    kf, pt, meas = [], [], []
    for k, T in enumerate(poses):
        Tcw = se3_inverse(T)
        m = CAM.project_stereo(X @ Tcw[:3, :3].T + Tcw[:3, 3])
        d = m[:, 0] - m[:, 2] + sigma_d * rng.standard_normal(n)
        m[:, :2] += sigma_px * rng.standard_normal((n, 2))
        m[:, 2] = m[:, 0] - d
        kf.append(np.full(n, k))
        pt.append(np.arange(n))
        meas.append(m)
    return np.concatenate(kf), np.concatenate(pt), np.concatenate(meas)


def test_variance_of_fitted_residuals_is_rescaled_to_the_noise():
    # N disparities of one depth, the depth fitted by their mean: residuals have variance sigma^2 (N-1)/N.
    rng = np.random.default_rng(3)
    sigma = 0.23
    for n_views in (2, 3, 5):
        d = 8.0 + sigma * rng.standard_normal((20_000, n_views))
        r = (d - d.mean(axis=1, keepdims=True)).ravel()
        point = np.repeat(np.arange(20_000), n_views)
        var, count = noise_variance_from_residuals(r, point)
        assert count == len(r)
        assert abs(np.sqrt(var) / sigma - 1.0) < 0.02
    # A point seen once says nothing about the noise.
    assert noise_variance_from_residuals(np.array([0.3]), np.array([0]))[1] == 0


def _stereo_window(rng, sigma_px: float, sigma_d: float, n_kf: int = 4, n_pts: int = 600):
    """Keyframes 0.5 m apart and points 4-15 m in front, seen by all, with Gaussian keypoint noise sigma_px and
    disparity noise sigma_d; returns the BA problem (model sigmas 1 px / 0.35 px, the first pose fixed)."""
    poses = np.array([se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5 * k])) for k in range(n_kf)])
    uv = np.column_stack([rng.uniform(200, 1040, n_pts), rng.uniform(60, 320, n_pts)])
    X = CAM.backproject(uv, rng.uniform(4.0, 15.0, n_pts)) + [0.0, 0.0, 0.5 * n_kf]
    kf, pt, meas = _stereo_observations(rng, poses, X, sigma_px, sigma_d)
    fixed = np.zeros(n_kf, bool)
    fixed[0] = True
    return BundleProblem(kf, pt, meas, np.ones(len(kf), bool), np.ones(len(kf)), 0.35, poses, X + 0.05, fixed)


def test_noise_read_from_a_bundle_solution_is_the_simulated_one():
    # The BA's model says 0.35 px; the data have 0.15 px (renders) and 0.3 px (a real rig): the estimate follows
    # the data (within 10 %: the point fit is also helped by the keypoints' triangulation), not the model.
    for sigma_d in (0.15, 0.3):
        rng = np.random.default_rng(11)
        prob = _stereo_window(rng, 0.3, sigma_d)
        res = solve_bundle(prob, CAM, iterations=10)
        noise = DisparityNoise(0.35, min_observations=100)
        assert noise.sigma_px == 0.35  # nothing seen yet: the model's
        use = res.inliers
        noise.observe(prob.kf[use], prob.pt[use], prob.meas[use], res.poses, res.points, CAM)
        assert abs(noise.sigma_px / sigma_d - 1.0) < 0.10, (sigma_d, noise.sigma_px)


def test_disparity_residuals_vanish_at_the_truth():
    rng = np.random.default_rng(1)
    prob = _stereo_window(rng, 0.0, 0.0, n_pts=50)
    r = disparity_residuals(prob.kf, prob.pt, prob.meas, prob.poses, prob.points - 0.05, CAM)
    np.testing.assert_allclose(r, 0.0, atol=1e-9)


def test_debiased_depth_of_several_stereo_views_is_unbiased():
    # A point on the optical axis at z, seen by N views of Gaussian disparity noise sigma: its MLE inverse depth
    # is the mean disparity, so fx b / mean(d) is biased far by z sigma^2 / (N d^2); moving it by var_z / z with
    # var_z = z^2 sigma^2 / (N d^2) (first-order propagation) removes the bias.
    rng = np.random.default_rng(5)
    sigma, n_trials = 0.35, 400_000
    for z, n_views in ((40.0, 1), (60.0, 2), (80.0, 3)):
        d_true = CAM.bf / z
        d = d_true + sigma * rng.standard_normal((n_trials, n_views))
        z_hat = CAM.bf / d.mean(axis=1)
        bias = sigma**2 / (n_views * d_true**2)  # relative, second order
        assert np.mean(z_hat) / z - 1.0 > 0.8 * bias
        pos = np.column_stack([np.zeros(n_trials), np.zeros(n_trials), z_hat])
        var_z = z_hat**2 * sigma**2 / (n_views * (CAM.bf / z_hat) ** 2)
        cov = np.zeros((n_trials, 3, 3))
        cov[:, 2, 2] = var_z
        moved = debias_points_along_rays(pos, cov, np.zeros(3), 1.0)
        np.testing.assert_allclose(moved[:, :2], 0.0)
        assert abs(np.mean(moved[:, 2]) / z - 1.0) < 0.2 * bias + 3 * np.std(z_hat) / z / np.sqrt(n_trials)


def test_debias_moves_along_the_ray_from_the_camera_and_is_capped():
    centre = np.array([1.0, 2.0, 3.0])
    pos = centre + np.array([[3.0, 0.0, 4.0], [0.0, 0.0, 10.0]])
    cov = np.stack([np.eye(3) * 0.5, np.eye(3) * 1e6])
    moved = debias_points_along_rays(pos, cov, centre, 2.0)
    np.testing.assert_allclose(moved[0], centre + np.array([3.0, 0.0, 4.0]) * (1.0 - 2.0 * 0.5 / 25.0))
    np.testing.assert_allclose(moved[1], centre + [0.0, 0.0, 9.5])  # 5 % of the distance at most


def _fused_depth_ratio(at_prior: bool, z: float, n_views: int, sigma: float = 0.35, n_points: int = 40_000) -> float:
    """Mean fused / true depth of points on n_points rays at depth z, made by keyframes.insert_keyframe from one
    noisy stereo view and fused with n_views - 1 more from the same pose (Gaussian disparity noise sigma, the
    model's; the debias k = 1 at that sigma)."""
    from vslam.mapping.keyframes import insert_keyframe
    from vslam.mapping.map import KeyframeLog, MapPoints
    from vslam.params import FrontendParams
    from vslam.tracking.features import Features, pyramid_scales
    from vslam.tracking.stereo_matching import StereoDepth

    p = FrontendParams()
    p.map.point_depth_debias = 1.0
    p.map.fuse_at_prior_depth = at_prior
    p.map.max_new_points = n_points
    p.stereo.disparity_sigma_px = sigma
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(100, 1140, n_points), rng.uniform(40, 330, n_points)])
    feats = Features(uv, np.zeros(n_points, np.int64), np.zeros(n_points), np.ones(n_points),
                     np.zeros((n_points, 32), np.uint8))
    log, pts = KeyframeLog(), MapPoints(n_points)
    d_true = CAM.bf / z
    point_of_feature = None
    for k in range(n_views):
        d = d_true + sigma * rng.standard_normal(n_points)
        depth = StereoDepth(uv[:, 0] - d, d, CAM.bf / d, np.ones(n_points), np.ones(n_points, bool),
                            np.zeros(n_points, bool))
        fi = np.arange(n_points) if k else np.zeros(0, np.int64)
        ids = point_of_feature[fi] if k else fi
        kf = insert_keyframe(log, pts, CAM, p, pyramid_scales(p.features), k, np.eye(4), feats, depth, ids, fi,
                             np.eye(6))
        if k == 0:
            point_of_feature = kf.point_ids.copy()
    assert pts.n == n_points
    return float(np.mean(pts.pos[:n_points, 2]) / z)


def test_fusing_at_the_prior_depth_keeps_the_fused_depth_unbiased():
    # A view's information grows with d^4: propagated at its own noisy disparity, it gives the views made near by
    # their noise more weight (the fused depth comes out near by ~2 sigma^2 / d^2 with two views); propagated at
    # the point's current depth, every view weighs alike and the debiased views average to the truth.
    z = 40.0
    b = 0.35**2 / (CAM.bf / z) ** 2  # one view's relative far bias
    for n_views in (2, 3):
        old = _fused_depth_ratio(False, z, n_views) - 1.0
        new = _fused_depth_ratio(True, z, n_views) - 1.0
        assert old < -1.0 * b, (n_views, old, b)
        assert abs(new) < 0.3 * b, (n_views, new, b)


def test_bundle_points_debiased_by_their_covariance_are_unbiased():
    # Points 90-140 m ahead seen by 3 keyframes with the noise the BA's model says (1 px keypoints, 0.35 px
    # disparities): the BA's depths are biased far (the inverse-depth MLE), by about var_r / r; moved by that,
    # computed from the BA's own point information, the mean depth is the true one.
    rng = np.random.default_rng(4)
    n_kf, n_pts = 3, 10000
    poses = np.array([se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5 * k])) for k in range(n_kf)])
    uv = np.column_stack([rng.uniform(300, 940, n_pts), rng.uniform(100, 280, n_pts)])
    X = CAM.backproject(uv, rng.uniform(90.0, 140.0, n_pts)) + [0.0, 0.0, 0.5 * (n_kf - 1)]
    kf, pt, meas = _stereo_observations(rng, poses, X, 1.0, 0.35)
    fixed = np.ones(n_kf, bool)
    fixed[-1] = False  # one free pose (the solver needs one); the others hold the gauge and the scale
    prob = BundleProblem(kf, pt, meas, np.ones(len(kf), bool), np.ones(len(kf)), 0.35, poses, X.copy(), fixed)
    res = solve_bundle(prob, CAM, iterations=10)
    ok = np.bincount(pt[res.inliers], minlength=n_pts) == n_kf
    centre = res.poses[-1][:3, 3]

    def rel_bias(points: np.ndarray) -> tuple[float, float]:
        """Mean relative depth error and its standard error."""
        e = np.linalg.norm(points[ok] - centre, axis=1) / np.linalg.norm(X[ok] - centre, axis=1) - 1.0
        return float(np.mean(e)), float(np.std(e) / np.sqrt(len(e)))

    from vslam.geometry.batched_3x3 import inverse_sym_3x3
    cov = inverse_sym_3x3(res.point_info)
    u = (res.points - centre) / np.linalg.norm(res.points - centre, axis=1)[:, None]
    expected = np.mean((np.einsum("ni,nij,nj->n", u, cov, u) / np.linalg.norm(res.points - centre, axis=1) ** 2)[ok])
    before, noise = rel_bias(res.points)
    after, _ = rel_bias(debias_points_along_rays(res.points, cov, centre, 1.0))
    assert before > 0.6 * expected and before > 4 * noise, (before, expected, noise)
    assert abs(after) < 0.25 * expected + 3 * noise, (after, expected, noise)


def test_bundle_points_without_information_stay_and_warn_nothing():
    # A BA point whose observations all became outliers has a zero information matrix: it is not moved, the others
    # move towards the camera centre by k var_r / r, and nothing is printed (the demo used to show a RuntimeWarning).
    pos = np.array([[0.0, 0.0, 20.0], [1.0, 0.0, 30.0]])
    info = np.zeros((2, 3, 3))
    info[1] = np.diag([100.0, 100.0, 4.0])  # sigma_z 0.5 m along (almost) the ray
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = debiased_bundle_points(pos, info, np.zeros(3), k=2.0)
    np.testing.assert_array_equal(out[0], pos[0])
    r = np.linalg.norm(pos[1])
    u = pos[1] / r
    var_r = u @ np.linalg.inv(info[1]) @ u
    np.testing.assert_allclose(out[1], pos[1] - u * 2.0 * var_r / r, rtol=1e-12)
