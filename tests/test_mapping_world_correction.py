"""Moving the map into the loop-corrected world (mapping.world_correction): closed-form rigid motions."""

from __future__ import annotations

import numpy as np

from vslam.geometry.se3 import se3_exp, se3_inverse
from vslam.mapping.map import Keyframe, KeyframeLog, MapPoints
from vslam.mapping.world_correction import move_map
from vslam.tracking.features import Features
from vslam.tracking.stereo_matching import StereoDepth


def _keyframe(k: int, pose: np.ndarray) -> Keyframe:
    empty = np.zeros(0)
    return Keyframe(k, k, pose, Features.empty(), StereoDepth(empty, empty, empty, empty, empty.astype(bool),
                                                               empty.astype(bool)), np.zeros(0, np.int64))


def test_points_move_rigidly_with_their_creating_keyframe():
    """Each keyframe takes its target pose; a point created by keyframe k keeps its coordinates in k's camera frame
    (so its projections into k are unchanged) and its information is rotated with it."""
    rng = np.random.default_rng(0)
    log = KeyframeLog()
    poses = [se3_exp(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 2, 3)]) for _ in range(3)]
    for k, T in enumerate(poses):
        log.keyframes.append(_keyframe(k, T.copy()))
    pts = MapPoints()
    X = rng.normal(0, 5, (30, 3))
    cov = np.tile(np.diag([0.01, 0.02, 0.3]), (30, 1, 1))
    creator = np.repeat(np.arange(3), 10)
    for k in range(3):
        sel = creator == k
        pts.add(X[sel], cov[sel], np.zeros((10, 32), np.uint8), np.zeros(10), np.zeros(10, np.int32),
                np.ones(10), np.zeros(10, bool), k)
    targets = {k: se3_exp(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 1, 3)]) @ poses[k] for k in range(3)}
    info0 = pts.info[:30].copy()
    C = move_map(log, pts, lambda kf: targets[kf.id])
    for k in range(3):
        np.testing.assert_allclose(log.keyframes[k].pose, targets[k], atol=1e-12)
        np.testing.assert_allclose(C[k], targets[k] @ se3_inverse(poses[k]), atol=1e-12)
        sel = creator == k
        Xc_before = (X[sel] - poses[k][:3, 3]) @ poses[k][:3, :3]
        Xc_after = (pts.pos[:30][sel] - targets[k][:3, 3]) @ targets[k][:3, :3]
        np.testing.assert_allclose(Xc_after, Xc_before, atol=1e-9)
        R = C[k][:3, :3]
        np.testing.assert_allclose(pts.info[:30][sel], R @ info0[sel] @ R.T, atol=1e-9)
