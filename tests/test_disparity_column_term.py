"""The disparity offset's term across the image (issue 11, session 11): d' = d + delta + per_u (u - cx). The
window's column term read from its own (scaled, i.e. wrong) poses on closed-form geometry with a known injected
error; the correction applied to a frame's depths and to a released keyframe's observations alike."""

from __future__ import annotations

import numpy as np
import pytest

from test_mapping_disparity_offset import KITTI_CAM, _synthetic_problem, _true_poses
from vslam.mapping.disparity_offset import column_term
from vslam.mapping.map import KeyframeObservations
from vslam.params import StereoParams
from vslam.tracking.stereo_matching import StereoDepth, correct_depth


@pytest.mark.parametrize("offset, per_u, pose_scale", [(0.0, 0.0, 1.0), (-0.1, -6e-4, 1.0), (0.05, 4e-4, 1.02)])
def test_column_term_reads_an_injected_slope_whatever_the_poses_scale(offset, per_u, pose_scale):
    """Disparities measured with an error offset + per_u (u - cx): the column term from poses that are exact or 2 %
    too long (what a run's own estimate can be; the scale goes to the fit's term in d) is the injected slope to
    4e-5 / px, 0 on an exact rig, and its sigma is below 4e-5 / px on 1500 points x 6 keyframes."""
    rng = np.random.default_rng(7)
    prob = _synthetic_problem(0.0, 1.5, rng, n_pts=1500, sigma_d=0.1)
    prob.disparity = prob.disparity + offset + per_u * (prob.uv[:, 0] - KITTI_CAM.cx)
    poses = _true_poses(1.5)
    poses[:, :3, 3] *= pose_scale
    c, sigma = column_term(prob, poses, KITTI_CAM, 0.1)
    assert abs(c - per_u) < 4e-5
    assert 0 < sigma < 4e-5


def test_column_term_needs_observations():
    """Too few usable observations: no reading (nan, inf)."""
    rng = np.random.default_rng(8)
    prob = _synthetic_problem(0.0, 1.5, rng, n_pts=20, sigma_d=0.1)
    c, sigma = column_term(prob, _true_poses(1.5), KITTI_CAM, 0.1, min_observations=200)
    assert np.isnan(c) and np.isinf(sigma)


def test_correct_depth_with_a_column_term_and_kept_observations_agree():
    """d' = d + delta + per_u (u - cx) at the left column u = u_right + d, u_right' = u - d', z = fx b / d'; a
    released keyframe's observations (add_disparity) move their right columns by exactly the same amount."""
    cam = KITTI_CAM
    p = StereoParams(min_disparity_px=0.25, far_baselines=40.0)
    u = np.array([100.0, 607.1928, 1100.0, 50.0])
    d = np.array([20.0, 9.0, 12.0, np.nan])
    ur = u - d
    valid = np.isfinite(d)
    depth = StereoDepth(ur, d, np.where(valid, cam.bf / d, np.inf), np.zeros(4), valid, np.zeros(4, bool))
    delta, per_u = -0.2, 6e-4
    out = correct_depth(depth, delta, cam, p, per_u)
    want = d[:3] + delta + per_u * (u[:3] - cam.cx)
    np.testing.assert_allclose(out.disparity[:3], want)
    np.testing.assert_allclose(out.u_right[:3], u[:3] - want)
    np.testing.assert_allclose(out.depth[:3], cam.bf / want)
    assert not out.valid[3]
    kept = KeyframeObservations(np.arange(4), np.column_stack([u, np.full(4, 100.0)]), ur.copy(), valid.copy(),
                                np.zeros(4, bool), np.zeros(4, np.int64))
    kept.add_disparity(delta, cam.bf, p.far_baselines * cam.baseline, p.min_disparity_px, per_u, cam.cx)
    np.testing.assert_allclose(kept.u_right[:3], out.u_right[:3])
    assert list(kept.far[:3]) == list(out.far[:3])


def test_correct_depth_takes_one_delta_per_feature():
    """A per-feature delta (stereo.disparity_per_level_px times each feature's ORB level) adds to each disparity
    alone: d' = d + delta_i, u_right' = u_right - delta_i, z = fx b / d'."""
    cam = KITTI_CAM
    p = StereoParams(min_disparity_px=0.25, far_baselines=40.0)
    d = np.array([20.0, 9.0, 12.0])
    ur = np.array([100.0, 200.0, 300.0])
    depth = StereoDepth(ur, d, cam.bf / d, np.zeros(3), np.ones(3, bool), np.zeros(3, bool))
    delta = 0.05 * np.array([0, 2, 6])
    out = correct_depth(depth, delta, cam, p)
    np.testing.assert_allclose(out.disparity, d + delta)
    np.testing.assert_allclose(out.u_right, ur - delta)
    np.testing.assert_allclose(out.depth, cam.bf / (d + delta))
