"""The run's seed reaches RANSAC: OpenCV's solvePnPRansac seeds its own RNG to one constant at every call, so
`seed` picks the order it samples from (seed 0: OpenCV's sequence, as a plain call)."""

from __future__ import annotations

import cv2
import numpy as np

from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse
from vslam.params import MotionParams
from vslam.tracking.motion import pnp_ransac, ransac_order

CAM = StereoCamera(718.856, 718.856, 607.19, 185.22, 0.537, 1241, 376)


def correspondences(seed: int = 0, n: int = 200, outliers: float = 0.45):
    """World points (n, 3) in front of an identity camera, their pixels with 0.5 px noise and a share of gross
    outliers (their mask)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-12, -3, 6], [12, 3, 45], (n, 3))
    uv = CAM.project(X) + rng.normal(0, 0.5, (n, 2))
    bad = rng.random(n) < outliers
    uv[bad] += rng.uniform(-60, 60, (int(bad.sum()), 2))
    return X, uv, bad


def reprojection_px(T_w_c: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixel distance (n,) of each world point's projection at pose T_w_c from its pixel."""
    T = se3_inverse(T_w_c)
    return np.linalg.norm(CAM.project(X @ T[:3, :3].T + T[:3, 3]) - uv, axis=1)


def test_seed_zero_is_opencvs_own_call():
    X, uv, _ = correspondences()
    p = MotionParams()
    T, inl = pnp_ransac(X, uv, CAM, np.eye(4), p, seed=0)
    ok, rvec, tvec, idx = cv2.solvePnPRansac(X, uv, CAM.K, None, iterationsCount=p.ransac_iterations,
                                             reprojectionError=p.ransac_reproj_px, confidence=p.ransac_confidence,
                                             flags=cv2.SOLVEPNP_EPNP)
    assert ok
    np.testing.assert_array_equal(np.flatnonzero(inl), np.sort(idx.ravel()))
    np.testing.assert_array_equal(ransac_order(5, 0), np.arange(5))
    np.testing.assert_array_equal(ransac_order(5, (0, 0)), np.arange(5))
    assert sorted(ransac_order(7, (-3, 2)).tolist()) == list(range(7))  # a negative seed is a seed too


def test_seeds_change_the_samples_and_inliers_map_back():
    X, uv, bad = correspondences(1)
    p = MotionParams()
    p.ransac_iterations = 10  # few samples: which ones are drawn shows in the result
    p.ransac_confidence = 0.5
    results = {}
    for seed in [0, 1, 2, 3, (1, 7), (1, 8)]:
        T, inl = pnp_ransac(X, uv, CAM, np.eye(4), p, seed=seed)
        T2, inl2 = pnp_ransac(X, uv, CAM, np.eye(4), p, seed=seed)
        np.testing.assert_array_equal(inl, inl2)  # the same seed, the same result
        if T is None:
            continue
        # The mask is in the caller's order: the points it marks reproject within the threshold at the pose.
        assert np.all(reprojection_px(T, X[inl], uv[inl]) <= p.ransac_reproj_px + 1e-6)
        results[str(seed)] = inl
    assert len(results) >= 4
    assert len({r.tobytes() for r in results.values()}) >= 2  # different seeds drew different samples
