"""Tracking when the constant-velocity model is wrong: a jump of several frames right after the first one (as on a
clip played at a fraction of its frames, or after dropped frames), checked against the ground truth."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vslam.datasets import open_sequence
from vslam.odometry import StereoOdometry
from vslam.params import FrontendParams

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
S2 = DATA / "kitti_odometry" / "sequences" / "S2"
S2_GT = DATA / "kitti_odometry" / "poses" / "S2.txt"
RAW = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"
RAW_GT = DATA / "kitti_raw" / "ground_truth" / "2011_09_26_drive_0001_sync.txt"


def _jump(seq_dir: Path, gt_file: Path, jump: int, params: FrontendParams):
    """Track frame 0, then frame `jump` as the next frame (identity velocity): its result and position error (m)."""
    seq = open_sequence(seq_dir)
    gt = np.loadtxt(gt_file).reshape(-1, 3, 4)
    vo = StereoOdometry(seq.camera, params)
    try:
        vo.process(0, seq[0].left, seq[0].right)
        res = vo.process(1, seq[jump].left, seq[jump].right)
    finally:
        vo.close()
    return res, float(np.linalg.norm(res.pose[:3, 3] - gt[jump][:, 3]))


@pytest.mark.skipif(not S2.exists(), reason=f"shared KITTI odometry clip S2 absent ({S2})")
def test_turning_jump_is_tracked_by_descriptor_fallback():
    """S2 turns ~5 deg per frame: from a standing start the projections miss, RANSAC finds no pose on them, and the
    descriptor-only match against the local map recovers the pose (it was reported lost before)."""
    res, err = _jump(S2, S2_GT, 2, FrontendParams())
    assert res.status == "ok"
    assert err < 0.25  # GT step ~2 m and 10 deg


@pytest.mark.skipif(not RAW.exists(), reason=f"shared KITTI raw clip absent ({RAW})")
def test_fast_jump_is_searched_again_from_the_estimate():
    """raw 0001 frames 0 -> 3 (4 m): the far points found by the wrong prediction leave the forward motion loose; a
    second search from the estimate (tracking.research_after_miss, on by default) finds the near points and the
    position error drops to the few-cm level."""
    p = FrontendParams()
    on = dataclasses.replace(p, tracking=dataclasses.replace(p.tracking, research_after_miss=True))
    off = dataclasses.replace(p, tracking=dataclasses.replace(p.tracking, research_after_miss=False))
    res_on, err_on = _jump(RAW, RAW_GT, 3, on)
    res_off, err_off = _jump(RAW, RAW_GT, 3, off)
    assert res_on.status == res_off.status == "ok"
    assert err_on < 0.08  # GT noise is ~3 cm per frame on this clip
    assert err_on < 0.5 * err_off


def _every_nth(seq_dir: Path, gt_file: Path, step: int, n: int, params: FrontendParams) -> tuple[np.ndarray, np.ndarray]:
    """Track frames 0, step, 2 step, ... (n of them) in order: estimated and true positions (n, 3), both in the
    first frame's coordinates."""
    seq = open_sequence(seq_dir)
    gt = np.loadtxt(gt_file).reshape(-1, 3, 4)
    idx = list(range(0, step * n, step))
    vo = StereoOdometry(seq.camera, params)
    try:
        est = np.array([vo.process(k, seq[i].left, seq[i].right).pose[:3, 3] for k, i in enumerate(idx)])
    finally:
        vo.close()
    T0 = np.vstack([gt[0], [0, 0, 0, 1]])
    true = np.array([(np.linalg.inv(T0) @ np.append(gt[i][:, 3], 1.0))[:3] for i in idx])
    return est, true


@pytest.mark.skipif(not S2.exists(), reason=f"shared KITTI odometry clip S2 absent ({S2})")
def test_turn_at_every_second_frame_keeps_its_steps():
    """S2 every 2nd frame (2 m and up to 10 deg a step): the projection matches after the turn can give a pose with
    few inliers that passes as tracked. Without tracking.fallback_below_inliers, steps came out 35-66 % short for
    eight frames (with map.point_depth_debias 2: 13.5 m off after 30 frames), or one step 76 % short (session 7's
    defaults: 1.73 m off); with it every step is within 20 % of the true one (the rig's stereo makes S2's steps 2-8 %
    long) and the end 0.87 m off."""
    est, true = _every_nth(S2, S2_GT, 2, 16, FrontendParams())
    step_est = np.linalg.norm(np.diff(est, axis=0), axis=1)
    step_true = np.linalg.norm(np.diff(true, axis=0), axis=1)
    assert np.all(np.abs(step_est / step_true - 1.0) < 0.2), np.round(step_est / step_true, 3)
    assert np.linalg.norm(est[-1] - true[-1]) < 1.5


def _searches(params: FrontendParams, n: int = 10) -> tuple[list[str], float]:
    """S2's first n frames tracked in order: which search found each frame's pose, and the largest position error
    against the ground truth in the first frame's coordinates, per metre of the true path."""
    seq = open_sequence(S2)
    gt = np.loadtxt(S2_GT).reshape(-1, 3, 4)
    vo = StereoOdometry(seq.camera, params)
    try:
        res = [vo.process(i, seq[i].left, seq[i].right) for i in range(n)]
    finally:
        vo.close()
    T0 = np.linalg.inv(np.vstack([gt[0], [0, 0, 0, 1]]))
    err = max(np.linalg.norm(r.pose[:3, 3] - (T0 @ np.append(gt[i][:, 3], 1.0))[:3]) for i, r in enumerate(res))
    path = float(np.sum(np.linalg.norm(np.diff(gt[:n, :, 3], axis=0), axis=1)))
    return [r.search for r in res[1:]], float(err) / path


@pytest.mark.skipif(not S2.exists(), reason=f"shared KITTI odometry clip S2 absent ({S2})")
def test_a_fallback_frame_near_the_prediction_keeps_the_motion_model():
    """S2 (1 m a frame) from a standing start: the second frame is found by the descriptor fallback, 1 m from the
    prediction at rest. That step is a velocity, not a jump (tracking.restart_jump_m 3 m), so the next frames are
    predicted from it and found by projection; restarting from rest after every fallback frame (restart_jump_m 0,
    the rule before session 12) leaves every later frame to the fallback too."""
    p = FrontendParams()
    searches, err = _searches(p)
    assert searches[0] == "brute" and "brute" not in searches[1:]
    assert err < 0.05  # S2's stereo reads its path ~3 % long against its ground truth (README)
    always = dataclasses.replace(p, tracking=dataclasses.replace(p.tracking, restart_jump_m=0.0))
    searches_old, _ = _searches(always)
    assert searches_old.count("brute") == len(searches_old)
