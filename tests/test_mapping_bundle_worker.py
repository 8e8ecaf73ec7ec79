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
