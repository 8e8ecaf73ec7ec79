"""The per-frame front-end object: a static camera stays put, a frame without texture is reported lost."""

from __future__ import annotations

import numpy as np

from conftest import data_path
from vslam.frontend.odometry import STAGES, StereoOdometry
from vslam.frontend.params import FrontendParams


def test_static_euroc_frames_and_lost_frame_reporting():
    from vslam.datasets import open_sequence

    seq = open_sequence(data_path("euroc", "V1_01_easy_micro"))
    vo = StereoOdometry(seq.camera, FrontendParams())
    results = [vo.process(i, seq[i].left, seq[i].right) for i in range(6)]
    assert results[0].status == "init" and results[0].is_keyframe
    assert all(r.status == "ok" and r.n_inliers > 200 for r in results[1:])
    positions = np.array([r.pose[:3, 3] for r in results])
    assert np.linalg.norm(positions, axis=1).max() < 0.01
    assert set(results[1].timings) == set(STAGES)
    assert results[1].hessian.shape == (6, 6) and np.all(np.linalg.eigvalsh(results[1].hessian) > 0)

    # A textureless frame cannot be tracked: it is reported lost and keeps the constant-velocity pose.
    blank = np.full_like(seq[6].left, 128)
    predicted = vo.pose @ vo.velocity
    lost = vo.process(6, blank, blank)
    assert lost.status == "lost" and lost.n_inliers < FrontendParams().motion.min_inliers
    np.testing.assert_allclose(lost.pose, predicted)
    assert vo.n_lost == 1
    # Tracking resumes on the next real frame.
    again = vo.process(7, seq[7].left, seq[7].right)
    assert again.status == "ok"
    vo.close()
