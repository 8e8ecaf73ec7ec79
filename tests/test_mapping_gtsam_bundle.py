"""The windowed bundle adjustment agrees with GTSAM's Levenberg-Marquardt on its stereo factors (the reference):
same window, noise, Huber kernel and outlier rounds, solved to convergence."""

from __future__ import annotations

import numpy as np
import pytest

from test_mapping_local_ba import CAM, window
from vslam.errors import VslamError
from vslam.geometry.se3 import se3_exp, se3_inverse, se3_log
from vslam.mapping.gtsam_bundle import solve_bundle_gtsam
from vslam.mapping.local_ba import BundleProblem, solve_bundle

pytest.importorskip("gtsam")


def noisy_problem(seed: int, n_pts: int = 150) -> tuple[BundleProblem, np.ndarray]:
    """A 4-keyframe window (first fixed) with 0.5 px noise, 5 % gross outliers (their mask) and a perturbed start."""
    rng = np.random.default_rng(seed)
    poses, X, kf, pt, meas, stereo = window(rng, n_pts=n_pts, noise=0.5)
    bad = rng.random(len(kf)) < 0.05
    meas[bad, :2] += rng.uniform(-30, 30, (bad.sum(), 2))
    start = poses.copy()
    for k in (1, 2, 3):
        start[k] = poses[k] @ se3_exp(rng.normal(0, [0.002] * 3 + [0.03] * 3))
    prob = BundleProblem(kf, pt, meas, stereo, np.full(len(kf), 0.5), 0.35 * 0.5, start,
                         X + rng.normal(0, 0.1, X.shape), np.array([True, False, False, False]))
    return prob, bad


def test_same_optimum_as_gtsam():
    prob, bad = noisy_problem(1)
    ours = solve_bundle(prob, CAM, iterations=60, min_gain=1e-12)
    ref = solve_bundle_gtsam(prob, CAM, iterations=60, min_gain=1e-12)
    np.testing.assert_array_equal(ours.inliers, ref.inliers)
    assert ours.inliers[bad].mean() < 0.1 and ours.inliers[~bad].mean() > 0.8  # the gross outliers were dropped
    for k in range(4):
        d = se3_log(se3_inverse(ours.poses[k]) @ ref.poses[k])
        np.testing.assert_allclose(d[3:], 0.0, atol=1e-6)  # metres
        np.testing.assert_allclose(d[:3], 0.0, atol=1e-7)  # radians
    # Points fixed by their inlier observations (a stereo one, or two or more) agree too; a far point seen once in
    # (u, v) only is free along its ray in both solvers.
    n_inl = np.bincount(prob.pt[ours.inliers], minlength=len(prob.points))
    has_stereo = np.bincount(prob.pt[ours.inliers & prob.stereo], minlength=len(prob.points)) > 0
    fixed_pts = has_stereo | (n_inl >= 2)
    assert fixed_pts.mean() > 0.8
    # (far mono points are weakly fixed along their ray: the tolerance grows with the distance)
    np.testing.assert_allclose(ours.points[fixed_pts], ref.points[fixed_pts], rtol=2e-6, atol=1e-5)


def test_offset_problems_are_refused():
    prob, _ = noisy_problem(2, n_pts=20)
    prob.offset = 0.0
    with pytest.raises(VslamError, match="offset"):
        solve_bundle_gtsam(prob, CAM)
