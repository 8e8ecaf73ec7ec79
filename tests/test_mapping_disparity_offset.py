"""Disparity-offset self-calibration: the window solver on closed-form synthetic geometry (known offset, noise),
the estimator inside the front-end on the built-in sample with the right images shifted by a known amount, the
gates (static rig, unbiased rig), and on KITTI S2 against the ground-truth path length."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import data_path
from vslam.mapping.disparity_offset import (
    DisparityOffset,
    DisparityOffsetParams,
    OffsetProblem,
    disparity_error_given_poses,
    offset_given_poses,
    solve_offset_problem,
)
from vslam.params import StereoParams
from vslam.tracking.stereo_matching import StereoDepth, correct_depth
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import make_pose, se3_inverse

ROOT = Path(__file__).resolve().parents[1]
KITTI_CAM = StereoCamera(718.856, 718.856, 607.1928, 185.2157, 0.537166, 1241, 376)


def _synthetic_problem(delta: float, step_m: float, rng: np.random.Generator, n_kf: int = 6, n_pts: int = 600,
                       sigma_px: float = 0.5, sigma_d: float = 0.2) -> OffsetProblem:
    """Keyframes moving `step_m` forward each (slight yaw), points 6-120 m ahead, noisy (u, v, d) with d_meas =
    d_true - delta; the solver starts from poses with a 5 % scale error and delta 0."""
    cam = KITTI_CAM
    poses = []
    for k in range(n_kf):
        yaw = 0.01 * k
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        poses.append(make_pose(R, np.array([0.02 * k, 0.0, k]) * step_m))
    poses = np.array(poses)
    z = 1.0 / rng.uniform(1 / 120.0, 1 / 6.0, n_pts) + step_m * n_kf
    X = np.column_stack([rng.uniform(-0.6, 0.6, n_pts) * z, rng.uniform(-0.15, 0.15, n_pts) * z, z])
    kf, pt, uv, disp = [], [], [], []
    for k in range(n_kf):
        Xc = (X - poses[k, :3, 3]) @ poses[k, :3, :3]
        u = cam.fx * Xc[:, 0] / Xc[:, 2] + cam.cx
        v = cam.fy * Xc[:, 1] / Xc[:, 2] + cam.cy
        d = cam.bf / Xc[:, 2] - delta
        kf.append(np.full(n_pts, k))
        pt.append(np.arange(n_pts))
        uv.append(np.column_stack([u, v]) + rng.normal(0, sigma_px, (n_pts, 2)))
        disp.append(d + rng.normal(0, sigma_d, n_pts))
    kf, pt, uv, disp = map(np.concatenate, (kf, pt, uv, disp))
    init = poses.copy()
    init[:, :3, 3] *= 1.05
    first = kf == 0
    Xc0 = cam.backproject(uv[first], cam.bf / np.maximum(disp[first], 0.5))
    return OffsetProblem(kf, pt, uv, disp, np.full(len(kf), sigma_px), sigma_d, init, Xc0, 0.0)


def test_solver_recovers_known_offset_within_sigma():
    """Closed-form geometry with a known offset: the estimate lies within 3 sigma, and sigma is honest (the spread
    of 8 noise draws is of the order of the reported sigma)."""
    rng = np.random.default_rng(3)
    est, sig = [], []
    for _ in range(8):
        sol = solve_offset_problem(_synthetic_problem(0.4, 1.0, rng), KITTI_CAM)
        assert sol.ok
        est.append(sol.delta)
        sig.append(sol.sigma)
    est, sig = np.array(est), np.array(sig)
    assert np.all(np.abs(est - 0.4) < 3 * sig + 1e-3)
    assert np.mean(sig) < 0.05
    assert 0.3 * np.mean(sig) < np.std(est) < 2.5 * np.mean(sig)


def _true_poses(step_m: float, n_kf: int = 6) -> np.ndarray:
    """The keyframe poses T_w_c of _synthetic_problem (before its 5 % scale error)."""
    out = []
    for k in range(n_kf):
        yaw = 0.01 * k
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        out.append(make_pose(R, np.array([0.02 * k, 0.0, k]) * step_m))
    return np.array(out)


@pytest.mark.parametrize("offset, per_u", [(0.0, 0.0), (-0.1, -6e-4)])
def test_disparity_error_given_poses_reads_an_injected_error_across_the_image(offset, per_u):
    """Disparities measured with an error offset + per_u (u - cx) (a right image scaled about cx, which a constant
    offset cannot express): triangulated from the pixels alone at the exact poses, the error read back per
    observation fits the injected one to 0.01 px and 4e-5 / px, and reads 0 on an exact rig."""
    rng = np.random.default_rng(5)
    prob = _synthetic_problem(0.0, 1.5, rng, n_pts=1500, sigma_d=0.1)
    injected = offset + per_u * (prob.uv[:, 0] - KITTI_CAM.cx)
    prob.disparity = prob.disparity + injected
    r = disparity_error_given_poses(prob, _true_poses(1.5), KITTI_CAM)
    assert len(r["error"]) > 2000
    w = 1.0 / (r["sigma"] ** 2 + 0.1**2)
    A = np.column_stack([np.ones(len(w)), r["uv"][:, 0] - KITTI_CAM.cx]) * np.sqrt(w)[:, None]
    a, c = np.linalg.lstsq(A, r["error"] * np.sqrt(w), rcond=None)[0]
    assert abs(a - offset) < 0.01
    assert abs(c - per_u) < 4e-5


def test_solver_without_translation_is_unobservable():
    """A rig that only rotates cannot tell an offset from depth: sigma is huge (or the system singular)."""
    sol = solve_offset_problem(_synthetic_problem(0.4, 0.0, np.random.default_rng(4)), KITTI_CAM)
    moving = solve_offset_problem(_synthetic_problem(0.4, 1.0, np.random.default_rng(4)), KITTI_CAM)
    # Only the slight change of depth with yaw is left to observe it: far beyond the adoption gate.
    p = DisparityOffsetParams()
    assert (not sol.ok) or sol.sigma * p.sigma_inflation > 3 * p.max_sigma_px
    assert sol.sigma > 10 * moving.sigma


def test_correct_depth_shifts_disparity_and_right_column():
    """d' = d + delta, u_right' = u_right - delta, z = fx b / d', far and validity recomputed."""
    cam = KITTI_CAM
    p = StereoParams(min_disparity_px=0.25, far_baselines=40.0)
    d = np.array([20.0, 9.0, 0.3, np.nan])
    ur = np.array([100.0, 200.0, 300.0, np.nan])
    valid = np.isfinite(d)
    depth = StereoDepth(ur, d, np.where(valid, cam.bf / d, np.inf), np.zeros(4), valid, np.zeros(4, bool))
    out = correct_depth(depth, -0.2, cam, p)
    np.testing.assert_allclose(out.disparity[:2], [19.8, 8.8])
    np.testing.assert_allclose(out.u_right[:2], [100.2, 200.2])
    np.testing.assert_allclose(out.depth[:2], cam.bf / np.array([19.8, 8.8]))
    assert list(out.valid) == [True, True, False, False]  # 0.3 - 0.2 < 0.25 px
    assert list(out.far) == [False, True, False, False]  # 386.2 / 8.8 = 43.9 m > 40 b = 21.5 m


def _offset_odometry(camera: StereoCamera, params: DisparityOffsetParams):
    """StereoOdometry with the given disparity-offset parameters."""
    from vslam.odometry import StereoOdometry
    from vslam.params import FrontendParams

    return StereoOdometry(camera, FrontendParams(disparity_offset=params))


def _run_sample(shift_px: float, n_frames: int, params: DisparityOffsetParams, record: bool = False
                ) -> DisparityOffset:
    """Front-end with the offset hook on the first frames of the built-in sample, every right image shifted right
    by shift_px (so the true offset is +shift_px); `record` keeps every solved window's problem."""
    from vslam.datasets import open_sequence

    seq = open_sequence(ROOT / "sequences" / "sample")
    odo = _offset_odometry(seq.camera, params)
    if record:
        odo.offset.recorded = []
    M = np.array([[1.0, 0.0, shift_px], [0.0, 1.0, 0.0]])
    try:
        for i in range(n_frames):
            f = seq[i]
            right = f.right if shift_px == 0 else cv2.warpAffine(
                f.right, M, f.right.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            odo.process(i, f.left, right)
    finally:
        odo.close()
    return odo.offset


@pytest.mark.slow
@pytest.mark.parametrize("shift", [1.0, 0.5, -1.0])
def test_sample_with_shifted_right_images(shift):
    """A known shift of the right images (+-1 px exact, 0.5 px interpolated) is recovered within two (inflated)
    sigmas, about 0.1 px, by the second window (fused estimate), and adopted; the first window's estimate is
    adopted too and then corrects the depths, so the second window measures the offset through corrected data
    (the rebase is exercised). Measured: 1.05, 0.485, -0.862 px, sigma 0.094-0.099."""
    p = DisparityOffsetParams(max_windows=2)
    off = _run_sample(shift, 40, p)
    assert len(off.history) == 2
    est = off.history[-1]
    assert est.sigma < 0.15 and abs(est.delta - shift) < 2 * est.sigma, off.summary()
    assert est.adopted and off.delta == est.delta


@pytest.mark.slow
def test_unshifted_sample_is_left_alone():
    """Perfect synthetic calibration: the estimates stay inside the dead band and nothing is adopted."""
    p = DisparityOffsetParams(max_windows=2)
    off = _run_sample(0.0, 40, p)
    assert len(off.history) == 2
    assert all(abs(e.delta) < p.min_offset_px and not e.adopted for e in off.history), off.summary()
    assert off.delta == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("shift", [0.0, 0.5])
def test_offset_with_ground_truth_poses_measures_the_rig(shift):
    """With every keyframe pose held at the renderer's exact poses, each window's measurements give the true offset
    (0, or the right images' interpolated shift) to 0.06 px, and their weighted mean to 0.03 px: the check
    scripts/bench_offset_gt.py makes of a clip's calibration against its ground truth. Measured on the 4 windows of
    60 frames: +0.039/+0.026/+0.001/-0.010 (mean +0.014) px unshifted."""
    from vslam.datasets import open_sequence

    seq = open_sequence(ROOT / "sequences" / "sample")
    gt = seq.ground_truth.poses
    gt = np.linalg.inv(gt[0]) @ gt
    off = _run_sample(shift, 60, DisparityOffsetParams(max_windows=10, converged_sigma_px=0.0), record=True)
    assert len(off.recorded) >= 3
    d, s = np.array([offset_given_poses(prob, gt[frames], seq.camera)[:2] for frames, prob in off.recorded]).T
    assert np.all(np.abs(d - shift) < 0.06) and np.all(s < 0.05), (d, s)
    w = 1.0 / s**2
    assert abs(np.sum(w * d) / np.sum(w) - shift) < 0.03, d


def test_static_euroc_keeps_zero():
    """The nearly static EuRoC micro clip: the window never spans enough translation; delta stays 0."""
    from vslam.datasets import open_sequence

    seq = open_sequence(data_path("euroc", "V1_01_easy_micro"))
    odo = _offset_odometry(seq.camera, DisparityOffsetParams())
    try:
        for i in range(0, len(seq), 2):
            f = seq[i]
            odo.process(i, f.left, f.right)
    finally:
        odo.close()
    assert odo.offset.history == [] and odo.offset.delta == 0.0


@pytest.mark.slow
def test_kitti_s2_offset_shortens_path_towards_ground_truth():
    """KITTI odometry S2 (path 5 % too long): the first window's offset is adopted and its solved keyframe poses
    span a path closer to the ground truth's than the front-end's own poses (oracle: official ground truth)."""
    from vslam.datasets import open_sequence

    seq = open_sequence(data_path("kitti_odometry", "sequences", "S2"))
    odo = _offset_odometry(seq.camera, DisparityOffsetParams(max_windows=1))
    off = odo.offset
    odo_poses = {}
    try:
        for i in range(25):
            f = seq[i]
            res = odo.process(i, f.left, f.right)
            if off.history:
                break
            if res.is_keyframe:  # the front-end's own pose (the adoption frame's is already rebased: not kept)
                odo_poses[res.keyframe.id] = (res.keyframe.frame_index, res.keyframe.pose.copy())
    finally:
        odo.close()
    assert off.history, "no window solved in 25 frames"
    est = off.history[0]
    assert est.adopted and est.delta > 0.25 and est.sigma < DisparityOffsetParams().max_sigma_px, off.summary()
    ids = est.keyframe_ids[:-1]  # the window's keyframes before the adoption frame
    frames = [odo_poses[k][0] for k in ids]
    gt = seq.ground_truth.poses[frames]

    def length(p: np.ndarray) -> float:
        rel = se3_inverse(p[0]) @ p
        return float(np.sum(np.linalg.norm(np.diff(rel[:, :3, 3], axis=0), axis=1)))

    own = np.array([odo_poses[k][1] for k in ids])
    err_own = abs(length(own) / length(gt) - 1.0)
    err_solved = abs(length(est.poses[:-1]) / length(gt) - 1.0)
    assert err_solved < err_own, (err_solved, err_own)
