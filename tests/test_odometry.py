"""The per-frame front-end object: a static camera stays put, a frame without texture is reported lost."""

from __future__ import annotations

import numpy as np

from conftest import data_path
from vslam.odometry import STAGES, StereoOdometry
from vslam.params import FrontendParams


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



def _track(seq, n: int, ba_async: bool, ba_process: bool = True) -> np.ndarray:
    params = FrontendParams()
    params.map.ba_async = ba_async
    params.map.ba_process = ba_process
    vo = StereoOdometry(seq.camera, params)
    poses = np.array([vo.process(i, seq[i].left, seq[i].right).pose for i in range(n)])
    vo.close()
    return poses


def test_local_mapping_thread_tracks_kitti_and_keeps_poses_rigid():
    """The bundle adjustment in the local-mapping thread (applied one frame later) tracks KITTI raw 0001 as well
    as the synchronous one, gives the same result on every run whatever the thread timing, and keeps every
    rotation orthonormal: poses re-expressed through adjusted keyframes must not compound rounding (before that
    was handled, R R^T - I doubled at every keyframe and reached 1e-3 by frame 46, then tracking broke)."""
    from vslam.datasets import open_sequence
    from vslam.evaluation import evaluate
    from vslam.trajectory.core import Trajectory

    seq = open_sequence(data_path("kitti_raw", "2011_09_26", "2011_09_26_drive_0001_sync"),
                        gt=data_path("kitti_raw", "ground_truth", "2011_09_26_drive_0001_sync.txt"))
    n = 60
    gt = seq.ground_truth.subset(np.arange(n))
    errors = {}
    for ba_async in (False, True):
        poses = _track(seq, n, ba_async)
        errors[ba_async] = evaluate(gt, Trajectory(gt.timestamps, poses), align="se3")["ape"]["rmse"]
        R = poses[:, :3, :3]
        assert np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() < 1e-9
    np.testing.assert_array_equal(_track(seq, n, True), poses)
    # The adjustment solved in the child process or in a thread of this one: the same poses, to rounding (the
    # child always runs one BLAS thread, this process may run several, which sum in another order).
    np.testing.assert_allclose(_track(seq, n, True, ba_process=False), poses, rtol=0, atol=1e-9)
    # 60 frames, ~65 m: both schedules within the clip's 0.10 m target (gt noise is a few cm).
    assert errors[True] < 0.10 and errors[False] < 0.10, errors
    assert abs(errors[True] - errors[False]) < 0.03, errors


def test_worker_threads_off_gives_the_same_poses():
    """tracking.worker_threads off (one core, as batch jobs run) and the default one-frame-ahead extraction in
    worker threads compute the same thing: equal poses frame by frame."""
    import dataclasses

    from pathlib import Path

    from vslam.datasets import open_sequence

    seq = open_sequence(Path(__file__).resolve().parents[1] / "sequences" / "sample")
    p = FrontendParams()
    off = dataclasses.replace(p, tracking=dataclasses.replace(p.tracking, worker_threads=False))
    poses = {}
    for name, params in (("threads", p), ("inline", off)):
        vo = StereoOdometry(seq.camera, params)
        pending = vo.extract_ahead(seq[0].left, seq[0].right)
        out = []
        for i in range(12):
            ahead = vo.extract_ahead(seq[i + 1].left, seq[i + 1].right)
            out.append(vo.process(i, seq[i].left, seq[i].right, pending).pose)
            pending = ahead
        vo.close()
        poses[name] = np.array(out)
    np.testing.assert_array_equal(poses["threads"], poses["inline"])


def test_extraction_workers_run_at_the_lower_priority():
    """tracking.extraction_nice raises the nice value of the two extraction threads only (Linux schedules threads
    by their own nice value), and the poses stay the same."""
    import dataclasses
    import os
    import sys
    import threading

    from pathlib import Path

    from vslam.datasets import open_sequence

    if not sys.platform.startswith("linux"):
        import pytest

        pytest.skip("per-thread nice values are a Linux feature")
    seq = open_sequence(Path(__file__).resolve().parents[1] / "sequences" / "sample")
    p = FrontendParams()
    nice = dataclasses.replace(p, tracking=dataclasses.replace(p.tracking, extraction_nice=3))
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    poses = {}
    for name, params in (("plain", p), ("nice", nice)):
        vo = StereoOdometry(seq.camera, params)
        seen = [vo.tracker._pool.submit(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id())).result()
                for _ in range(4)]
        assert set(seen) == {base + params.tracking.extraction_nice}, (name, seen)
        out = [vo.process(i, seq[i].left, seq[i].right).pose for i in range(6)]
        vo.close()
        poses[name] = np.array(out)
    # The calling thread keeps its priority.
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base
    np.testing.assert_array_equal(poses["plain"], poses["nice"])
