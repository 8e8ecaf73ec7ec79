"""Windowed bundle adjustment on a synthetic window with known poses and points."""

from __future__ import annotations

import numpy as np

from vslam.mapping.local_ba import BundleProblem, solve_bundle
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_exp, se3_inverse, se3_log

CAM = StereoCamera(718.856, 718.856, 607.19, 185.22, 0.537, 1241, 376)


def window(rng, n_kf=4, n_pts=300, noise=0.0, far_mono=True):
    """Keyframes driving forward 1 m apart (turning slightly) and points seen by all of them; points beyond 40
    baselines are flagged not stereo, and their u_right is nan when far_mono."""
    poses = np.array([se3_exp(np.array([0.0, 0.01 * k, 0.0, 0.0, 0.0, 1.0 * k])) for k in range(n_kf)])
    uv = np.column_stack([rng.uniform(200, 1040, n_pts), rng.uniform(60, 320, n_pts)])
    z = rng.uniform(8.0, 60.0, n_pts)
    X = CAM.backproject(uv, z) + [0.0, 0.0, n_kf]  # in front of the last keyframe too
    kf, pt, meas = [], [], []
    for k in range(n_kf):
        Tcw = se3_inverse(poses[k])
        Xc = X @ Tcw[:3, :3].T + Tcw[:3, 3]
        m = CAM.project_stereo(Xc)
        m[:, :2] += rng.normal(0, noise, (n_pts, 2))
        m[:, 2] = m[:, 0] - (m[:, 0] - m[:, 2] + rng.normal(0, noise * 0.35, n_pts))
        kf.append(np.full(n_pts, k))
        pt.append(np.arange(n_pts))
        meas.append(m)
    kf, pt, meas = np.concatenate(kf), np.concatenate(pt), np.concatenate(meas)
    depth = np.tile(z, n_kf)
    stereo = depth < 40 * CAM.baseline  # far points: (u, v) only
    if far_mono:
        meas[~stereo, 2] = np.nan
    return poses, X, kf, pt, meas, stereo


def test_bundle_recovers_exact_window_from_perturbed_start():
    rng = np.random.default_rng(0)
    poses, X, kf, pt, meas, stereo = window(rng)
    fixed = np.array([True, False, False, False])
    start_poses = poses.copy()
    for k in (1, 2, 3):
        start_poses[k] = poses[k] @ se3_exp(rng.normal(0, [0.003] * 3 + [0.05] * 3))
    start_pts = X + rng.normal(0, 0.2, X.shape)
    prob = BundleProblem(kf, pt, meas, stereo, np.ones(len(kf)), 0.35, start_poses, start_pts, fixed)
    res = solve_bundle(prob, CAM, iterations=20)
    assert res.cost_after < 1e-6 * res.cost_before
    for k in range(4):
        np.testing.assert_allclose(se3_log(se3_inverse(poses[k]) @ res.poses[k]), 0.0, atol=1e-6)
    np.testing.assert_allclose(res.points, X, atol=1e-4)
    np.testing.assert_array_equal(res.poses[0], start_poses[0])  # the fixed keyframe did not move


def test_bundle_with_noise_improves_poses_and_rejects_outliers():
    rng = np.random.default_rng(1)
    poses, X, kf, pt, meas, stereo = window(rng, noise=0.5)
    bad = rng.random(len(kf)) < 0.05
    meas[bad, :2] += rng.uniform(-30, 30, (bad.sum(), 2))
    start_poses = poses.copy()
    for k in (1, 2, 3):
        start_poses[k] = poses[k] @ se3_exp(rng.normal(0, [0.002] * 3 + [0.03] * 3))
    start_pts = X + rng.normal(0, 0.1, X.shape)
    fixed = np.array([True, False, False, False])
    prob = BundleProblem(kf, pt, meas, stereo, np.full(len(kf), 0.5), 0.35 * 0.5, start_poses, start_pts, fixed)
    res = solve_bundle(prob, CAM)
    before = max(np.linalg.norm(se3_log(se3_inverse(poses[k]) @ start_poses[k])[3:]) for k in (1, 2, 3))
    after = max(np.linalg.norm(se3_log(se3_inverse(poses[k]) @ res.poses[k])[3:]) for k in (1, 2, 3))
    assert after < 0.01 < before
    assert res.inliers[bad].mean() < 0.1 and res.inliers[~bad].mean() > 0.9
    # Point information is positive definite for points keeping inlier observations from two keyframes.
    seen = np.bincount(pt[res.inliers], minlength=len(X)) >= 2
    assert seen.mean() > 0.9
    assert np.all(np.linalg.eigvalsh(res.point_info[seen]) > 0)


def test_per_observation_disparity_sigma():
    rng = np.random.default_rng(2)
    poses, X, kf, pt, meas, stereo = window(rng, noise=0.5)
    fixed = np.array([True, False, False, False])
    start = poses.copy()
    for k in (1, 2, 3):
        start[k] = poses[k] @ se3_exp(rng.normal(0, [0.002] * 3 + [0.03] * 3))
    start_pts = X + rng.normal(0, 0.1, X.shape)
    sigma = np.full(len(kf), 0.5)
    sd = rng.uniform(0.1, 0.5, len(kf))
    # One disparity sigma per observation follows its observation: shuffling the observations changes nothing but
    # the order of the sums.
    a = solve_bundle(BundleProblem(kf, pt, meas, stereo, sigma, sd, start, start_pts, fixed), CAM)
    p = rng.permutation(len(kf))
    b = solve_bundle(BundleProblem(kf[p], pt[p], meas[p], stereo[p], sigma[p], sd[p], start, start_pts, fixed), CAM)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-9)
    np.testing.assert_allclose(a.points, b.points, atol=1e-7)
    c = solve_bundle(BundleProblem(kf, pt, meas, stereo, sigma, sd[p], start, start_pts, fixed), CAM)
    assert np.abs(c.points - a.points).max() > 1e-4  # (the test can tell the sigmas apart)
    # Far points' disparities given with a wide sigma (as the front-end does) on an exact window: still exact.
    poses, X, kf, pt, meas, stereo = window(np.random.default_rng(0), far_mono=False)
    start_pts = X + rng.normal(0, 0.2, X.shape)
    sd = np.where(stereo, 0.35, 1.4)
    prob = BundleProblem(kf, pt, meas, np.ones(len(kf), bool), np.ones(len(kf)), sd, poses, start_pts, fixed)
    res = solve_bundle(prob, CAM, iterations=20)
    np.testing.assert_allclose(res.points, X, atol=1e-6)


def test_whitened_jacobians_match_central_differences():
    """Every row of residual_jacobians (pose, offset, point) is minus the derivative of the whitened residual."""
    from vslam.tracking.motion import measurement_covariance, whitening
    from vslam.tracking.whitened_stereo import (
        OFFSET, POINT, POSE, camera_points, residual_jacobians, upper_entries, whitened_residuals,
    )

    rng = np.random.default_rng(3)
    poses, X, kf, pt, meas, stereo = window(rng, n_kf=2, n_pts=40, noise=0.5)
    sel = kf == 1
    pts_w, z, st = X[pt[sel]].T.copy(), np.nan_to_num(meas[sel].T), stereo[sel]
    W = upper_entries(whitening(measurement_covariance(np.full(sel.sum(), 0.7), 0.3, st), st))
    T, off, blocks = poses[1], 0.2, [slice(0, int(sel.sum()))]

    def res(T, pts, off):
        Tcw = se3_inverse(T)[None]
        return whitened_residuals(z, camera_points(blocks, Tcw, pts), CAM, W, off)

    Tcw = se3_inverse(T)[None]
    Xc = camera_points(blocks, Tcw, pts_w)
    J = residual_jacobians(Xc, Tcw[:, :3, :3], blocks, CAM, W, res(T, pts_w, off))
    h = 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        num = (res(T @ se3_exp(d), pts_w, off) - res(T @ se3_exp(-d), pts_w, off)) / (2 * h)
        np.testing.assert_allclose(-J[:, POSE][:, i], num, rtol=1e-5, atol=1e-5)
    num = (res(T, pts_w, off + h) - res(T, pts_w, off - h)) / (2 * h)
    np.testing.assert_allclose(-J[:, OFFSET], num, rtol=1e-6, atol=1e-8)
    for j in range(3):
        d = np.zeros((3, 1))
        d[j] = h
        num = (res(T, pts_w + d, off) - res(T, pts_w - d, off)) / (2 * h)
        np.testing.assert_allclose(-J[:, POINT][:, j], num, rtol=1e-5, atol=1e-5)


def test_compiled_passes_match_numpy_rows():
    """The compiled passes (whitened_stereo: whitening, motion-only normal equations; bundle_kernels: BA residuals
    and normal equations) give the sums of the numpy rows (residual_jacobians, whitened_residuals, motion.whitening)
    they replace in the hot paths."""
    from vslam.tracking.motion import measurement_covariance, whitening
    from vslam.mapping.bundle_kernels import bundle_normal_equations, bundle_residuals
    from vslam.tracking.whitened_stereo import (
        OFFSET, POINT, POSE, RESIDUAL, camera_points, pose_normal_equations, residual_jacobians, stereo_whitening,
        upper_entries, whitened_residuals,
    )

    rng = np.random.default_rng(4)
    poses, X, kf, pt, meas, stereo = window(rng, n_kf=3, n_pts=50, noise=0.5)
    order = np.argsort(kf, kind="stable")
    kf, pt, meas, stereo = kf[order], pt[order], meas[order], stereo[order]
    O, P = len(kf), len(X)
    sigma = rng.uniform(0.5, 2.0, O)
    sigma_d = rng.uniform(0.2, 0.5, O)
    z = np.ascontiguousarray(np.nan_to_num(meas).T)
    Tcw = se3_inverse(poses)
    blocks = [slice(int(np.searchsorted(kf, k)), int(np.searchsorted(kf, k, "right"))) for k in range(3)]
    # Whitening, with and without the map points' covariances projected at their camera-frame positions.
    W = upper_entries(whitening(measurement_covariance(sigma, sigma_d, stereo), stereo))
    np.testing.assert_allclose(stereo_whitening(sigma, sigma_d, stereo, CAM), W, rtol=1e-12, atol=1e-15)
    A = rng.normal(0, 0.05, (O, 3, 3))
    cov_w = A @ np.swapaxes(A, 1, 2) + 1e-4 * np.eye(3)
    sel = kf == 1
    Xc1 = camera_points([slice(0, int(sel.sum()))], Tcw[1:2], X[pt[sel]].T.copy())
    R = Tcw[1, :3, :3]
    Jproj = CAM.stereo_jacobian(Xc1.T)
    W1 = upper_entries(whitening(measurement_covariance(sigma[sel], sigma_d[sel], stereo[sel]), stereo[sel], Jproj,
                                 R @ cov_w[sel] @ R.T))
    W1c = stereo_whitening(sigma[sel], sigma_d[sel], stereo[sel], CAM, Xc1, R, cov_w[sel])
    np.testing.assert_allclose(W1c, W1, rtol=1e-10, atol=1e-14)
    # Bundle residuals and normal equations (one fixed keyframe, with the offset).
    off = 0.3
    Xc = camera_points(blocks, Tcw, X.T[:, pt])
    rw = whitened_residuals(z, Xc, CAM, W, off)
    Xk, rwk, chi2k = bundle_residuals(Tcw, kf, X, pt, z, W, CAM, off)
    np.testing.assert_allclose(Xk, Xc, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(rwk, rw, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(chi2k, np.sum(rw**2, axis=0), rtol=1e-10, atol=1e-10)
    J = residual_jacobians(Xc, Tcw[:, :3, :3], blocks, CAM, W, rw)
    w = rng.uniform(0.0, 1.0, O)
    free_slot = np.array([-1, 0, 1])
    Hcc, bc, Wf, Hpp, bp = bundle_normal_equations(Xc, rw, W, Tcw[:, :3, :3], kf, free_slot, pt, w, P, True, CAM)
    Jw = J * w
    for f, k in enumerate((1, 2)):
        b = blocks[k]
        Hb = np.einsum("qin,qjn->ij", Jw[:, POSE, b], J[:, : OFFSET + 1, b])
        np.testing.assert_allclose(Hcc[6 * f : 6 * f + 6, 6 * f : 6 * f + 6], Hb[:, :6], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(bc[6 * f : 6 * f + 6], Hb[:, RESIDUAL], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(Hcc[6 * f : 6 * f + 6, -1], Hb[:, OFFSET], rtol=1e-9, atol=1e-6)
        for i in np.flatnonzero(kf == k)[:5]:
            np.testing.assert_allclose(Wf[6 * f : 6 * f + 6, 3 * pt[i] : 3 * pt[i] + 3],
                                       Jw[:, POSE, i].T @ J[:, POINT, i], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(Hcc[-1, -1], np.sum(Jw[:, OFFSET] * J[:, OFFSET]), rtol=1e-9)
    np.testing.assert_allclose(bc[-1], np.sum(Jw[:, OFFSET] * J[:, RESIDUAL]), rtol=1e-9, atol=1e-9)
    for p in (0, 7, P - 1):
        o = pt == p
        np.testing.assert_allclose(Hpp[p], np.einsum("qin,qjn->ij", Jw[:, POINT][:, :, o], J[:, POINT][:, :, o]),
                                   rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(bp[p], np.einsum("qin,qn->i", Jw[:, POINT][:, :, o], J[:, RESIDUAL][:, o]),
                                   rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(Wf[-1, 3 * p : 3 * p + 3],
                                   np.einsum("qin,qn->i", Jw[:, POINT][:, :, o], J[:, OFFSET][:, o]), rtol=1e-9,
                                   atol=1e-9)
    # Motion-only normal equations of keyframe 1 (Huber weights on top of the given ones).
    pts1 = np.ascontiguousarray(X[pt[sel]].T)
    z1 = z[:, sel].copy()
    rw1 = whitened_residuals(z1, Xc1, CAM, W1)
    J1 = residual_jacobians(Xc1, Tcw[1:2, :3, :3], [slice(0, int(sel.sum()))], CAM, W1, rw1, points=False)
    huber = np.full(int(sel.sum()), 1.5)
    e = np.sqrt(np.sum(rw1**2, axis=0))
    w1 = np.where(e > huber, huber / e, 1.0) * w[sel]
    Hg, chi2, zc = pose_normal_equations(Tcw[1], pts1, z1, W1c, CAM, huber, True, w[sel])
    Hg_np = np.tensordot(J1[:, POSE] * w1, J1[:, : RESIDUAL + 1], axes=([0, 2], [0, 2]))
    np.testing.assert_allclose(Hg, Hg_np, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(chi2, e**2, rtol=1e-9)
    np.testing.assert_allclose(zc, Xc1[2], rtol=1e-14)


def test_fixed_observers_join_the_window_with_their_kept_measurements():
    """map.ba_fixed_keyframes: on the built-in sample, the keyframes outside the window that observed most of its
    points are added held fixed, with exactly the measurements they kept when their per-feature data was released,
    only of points the window observes; an outlier found among them is dropped from their kept record."""
    from pathlib import Path

    from vslam.datasets import open_sequence
    from vslam.mapping.bundle_jobs import apply_bundle, prepare_bundle
    from vslam.odometry import StereoOdometry
    from vslam.params import FrontendParams

    seq = open_sequence(Path(__file__).resolve().parents[1] / "sequences" / "sample")
    params = FrontendParams()
    params.map.ba_fixed_keyframes = 3
    params.map.ba_async = False
    odo = StereoOdometry(seq.camera, params)
    try:
        for i in range(30):
            f = seq[i]
            odo.process(i, f.left, f.right)
        job = prepare_bundle(odo.log, odo.points, params, odo.mapping.scales)
    finally:
        odo.close()
    assert job is not None and 1 <= len(job.fixed_kfs) <= 3
    n_win = len(job.window)
    window_ids = {kf.id for kf in job.window}
    assert all(kf.id not in window_ids and kf.kept is not None for kf in job.fixed_kfs)
    assert list(job.problem.fixed) == [True] + [False] * (n_win - 1) + [True] * len(job.fixed_kfs)
    seen_by_window = set(job.point_ids[job.problem.pt[job.kf_slot < n_win]])
    for j, kf in enumerate(job.fixed_kfs):
        rows = np.flatnonzero(job.kf_slot == n_win + j)
        assert len(rows) > 0
        i = job.feat[rows]
        np.testing.assert_array_equal(job.point_ids[job.problem.pt[rows]], kf.kept.point_ids[i])
        assert set(kf.kept.point_ids[i]) <= seen_by_window
        np.testing.assert_array_equal(job.problem.meas[rows, :2], kf.kept.uv[i])
        np.testing.assert_array_equal(job.problem.stereo[rows], kf.kept.stereo[i])
        np.testing.assert_array_equal(job.problem.poses[n_win + j], kf.pose)
    res = solve_bundle(job.problem, seq.camera)
    np.testing.assert_array_equal(res.poses[n_win:], job.problem.poses[n_win:])  # held fixed
    res.inliers[np.flatnonzero(job.kf_slot == n_win)[0]] = False  # an outlier in the first fixed keyframe
    first = job.fixed_kfs[0]
    k = job.feat[np.flatnonzero(job.kf_slot == n_win)[0]]
    apply_bundle(job, res, odo.points)
    assert first.kept.point_ids[k] == -1
