"""The bundle-adjustment child process returns exactly what the in-process solver returns, and falls back to the
in-process solver when the child is gone."""

from __future__ import annotations

import warnings

import numpy as np
from test_mapping_local_ba import CAM, window

from vslam.mapping.bundle_worker import BundleWorker
from vslam.mapping.local_ba import BundleProblem, BundleResult, solve_bundle
from vslam.geometry.se3 import se3_exp


def _problem(seed: int) -> BundleProblem:
    rng = np.random.default_rng(seed)
    poses, X, kf, pt, meas, stereo = window(rng, noise=0.5)
    start = poses.copy()
    for k in (1, 2, 3):
        start[k] = poses[k] @ se3_exp(rng.normal(0, [0.002] * 3 + [0.03] * 3))
    fixed = np.array([True, False, False, False])
    return BundleProblem(kf, pt, meas, stereo, np.full(len(kf), 0.5), 0.175, start, X + rng.normal(0, 0.1, X.shape),
                         fixed)


def _assert_same(a: BundleResult, b: BundleResult) -> None:
    for name in ("poses", "points", "point_info", "inliers"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.cost_before == b.cost_before and a.cost_after == b.cost_after


def test_worker_process_matches_in_process_solver():
    worker = BundleWorker(nice=5)
    try:
        assert worker.alive
        for seed in (0, 1):  # two requests through the same child
            prob = _problem(seed)
            _assert_same(worker.solve(prob, CAM, 5, 0.01), solve_bundle(prob, CAM, iterations=5, min_gain=0.01))
    finally:
        worker.close()
    assert not worker.alive


def test_worker_falls_back_in_process_when_child_died(monkeypatch):
    worker = BundleWorker()
    worker._proc.kill()
    worker._proc.wait()
    monkeypatch.setattr(worker._proc, "poll", lambda: None)  # not yet noticed: the request itself fails
    prob = _problem(2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = worker.solve(prob, CAM, 5, 0.01)
    assert any("worker process failed" in str(w.message) for w in caught)
    _assert_same(res, solve_bundle(prob, CAM, iterations=5, min_gain=0.01))
    assert not worker.alive  # later requests go straight to the in-process solver
    _assert_same(worker.solve(prob, CAM, 5, 0.01), res)
    worker.close()


def test_child_started_early_is_taken_by_the_worker_at_its_nice_only():
    from vslam import child_start

    child_start.start_bundle_child_early(7)
    early = child_start._started[7]
    other = BundleWorker(nice=6)  # another nice: a child of its own
    worker = BundleWorker(nice=7)
    try:
        assert other._proc is not early and worker._proc is early  # the early child answers this worker
        prob = _problem(3)
        _assert_same(worker.solve(prob, CAM, 5, 0.01), solve_bundle(prob, CAM, iterations=5, min_gain=0.01))
        assert child_start.take_bundle_child(7) is None  # taken once
    finally:
        worker.close()
        other.close()
    child_start.start_bundle_child_early(8)
    left = child_start._started[8]
    child_start.discard_early_children()  # nobody took it: its input closes and it exits
    assert left.wait(timeout=60) == 0 and not child_start._started


def test_warm_up_window_solves_to_its_true_pose():
    from vslam.mapping.bundle_worker import warm_up

    res = warm_up()  # exact measurements of a 0.3 m step: the solve must find it
    np.testing.assert_allclose(res.poses[1][:3, 3], [0.0, 0.0, 0.3], atol=1e-4)
    np.testing.assert_allclose(res.poses[1][:3, :3], np.eye(3), atol=1e-5)
    assert res.cost_after < 1e-6 * res.cost_before
