"""Map reuse on a stretch driven many times. Which keyframes count as an earlier pass's: once a pass makes no
keyframes, the newest keyframes (by id) were made long ago and are an earlier pass's too, so the end of a clip driven
back and forth is recognised as mapped (oracle: keyframes constructed on a line, one metre apart, each observing its
own points). And the sample's first 40 frames driven back and forth (oracle: its exact ground truth)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.mapping.covisibility import Covisibility, earlier_pass
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints
from vslam.params import MapParams

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import clip_views  # noqa: E402

N_KF, PTS = 20, 30


def test_earlier_pass_by_rank_and_by_age():
    """A keyframe is an earlier pass's when it is not among the newest local_keyframes, or when it was made more
    than local_keyframes * keyframe_max_frames frames ago (even if no newer keyframe exists)."""
    mp = MapParams(local_keyframes=10, keyframe_max_frames=10)
    ids = np.arange(20)
    frames = ids * 2  # keyframes at frames 0, 2, ..., 38
    assert earlier_pass(ids, frames, 20, 40, mp).tolist() == [True] * 10 + [False] * 10
    # 200 frames on without a new keyframe: all of them are an earlier pass's.
    assert earlier_pass(ids, frames, 20, 240, mp).all()
    # 110 and 130 frames on: those made before frame 10 (30) count by age too.
    assert earlier_pass(ids, frames, 20, 110, mp).tolist() == [True] * 10 + [False] * 10
    assert earlier_pass(ids, frames, 20, 130, mp).tolist() == [True] * 15 + [False] * 5


def _line_map(mp: MapParams) -> tuple[KeyframeLog, MapPoints]:
    """N_KF keyframes at z = 0, 1, ... m (frames 0, 1, ...), keyframe k observing points k*PTS .. (k+1)*PTS-1."""
    log, pts = KeyframeLog(), MapPoints()
    rng = np.random.default_rng(0)
    for k in range(N_KF):
        pose = np.eye(4)
        pose[2, 3] = float(k)
        X = rng.uniform([-5, -2, k + 5], [5, 2, k + 30], (PTS, 3))
        ids = pts.add(X, np.tile(np.eye(3) * 0.01, (PTS, 1, 1)), np.zeros((PTS, 32), np.uint8), np.zeros(PTS),
                      np.zeros(PTS, np.int32), np.linalg.norm(X - pose[:3, 3], axis=1), np.zeros(PTS, bool), k)
        pts.observe(ids, k)
        log.keyframes.append(Keyframe(k, k, pose, None, None, ids))
    return log, pts


def test_the_newest_keyframes_cover_a_revisit_long_after():
    """A frame at keyframe 15's pose tracking keyframe 15's points: right after the pass (frame 20) keyframe 15 is
    among the newest and does not cover it (a keyframe may be needed); 200 frames later, with no keyframe made
    since, it does (no keyframe is added where the map already has one)."""
    mp = MapParams()
    log, pts = _line_map(mp)
    cov = Covisibility(log, pts, mp)
    pose = log.keyframes[15].pose.copy()
    inliers = np.arange(15 * PTS, 16 * PTS)
    cov.update(inliers, frame_index=20)
    assert cov.covisible[0] == 15
    assert not cov.covered_by_old_keyframe(pose)
    cov.update(inliers, frame_index=20 + 200)
    assert cov.covered_by_old_keyframe(pose)
    # An old keyframe by rank covers it whenever it is seen: keyframe 5, frame 20.
    cov.update(np.arange(5 * PTS, 6 * PTS), frame_index=20)
    assert cov.covered_by_old_keyframe(log.keyframes[5].pose)
    # Too far from every covisible keyframe: not covered, however old they are.
    far = pose.copy()
    far[2, 3] += 3.0
    cov.update(inliers, frame_index=20 + 200)
    assert not cov.covered_by_old_keyframe(far)


@pytest.mark.slow
def test_sample_stretch_driven_back_and_forth(tmp_path):
    """The sample's first 40 frames driven forward and back 8 times (313 frames): every frame is tracked, each
    later pass adds fewer keyframes than the first, and the APE stays within 0.05 m of the exact ground truth.
    Before the motion-only refinement's whitening was factorised from the last row up, map points with a huge
    covariance along one direction turned poses into NaN here: 5-7 frames lost, APE 0.08-0.54 m."""
    from vslam.config import Config
    from vslam.datasets import open_sequence
    from vslam.evaluation.alignment import umeyama
    from vslam.outputs import read_frame_log
    from vslam.pipeline import run_pipeline
    from vslam.trajectory.io import read_kitti

    n_clip, passes = 40, 8
    seq = clip_views.open_clip(clip_views.SAMPLE)
    view = clip_views.write_view(seq, tmp_path / "view", clip_views.forward_backward_laps(n_clip, passes))
    cfg = Config()
    cfg.run.progress = False
    cfg.run.report = False
    cfg.run.export_map = cfg.run.export_colmap = False
    run_pipeline(open_sequence(view), tmp_path / "run", cfg)
    fr = read_frame_log(tmp_path / "run" / "frames.csv")
    assert np.all(fr["status"][1:] == "ok")
    kf = np.asarray(fr["keyframe"], int)
    bounds = np.r_[0, n_clip + np.arange(passes) * (n_clip - 1)]
    per_pass = [int(kf[a:b].sum()) for a, b in zip(bounds[:-1], bounds[1:])]
    assert max(per_pass[1:]) < per_pass[0], per_pass
    est = read_kitti(tmp_path / "run" / "trajectory.kitti.txt").poses
    gt = read_kitti(view.parent.parent / "poses" / "00.txt").poses
    R, t, _ = umeyama(est[:, :3, 3], gt[:, :3, 3])
    ape = float(np.sqrt(np.mean(np.sum((est[:, :3, 3] @ R.T + t - gt[:, :3, 3]) ** 2, axis=1))))
    assert ape <= 0.05, ape
