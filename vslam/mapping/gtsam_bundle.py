"""The windowed bundle adjustment of `local_ba.solve_bundle` through GTSAM: the same window, measurements, noise,
Huber kernel and outlier rounds, solved by GTSAM's Levenberg-Marquardt on its stereo factors.

It is the reference the project's own solver must agree with (tests/test_mapping_gtsam_bundle.py) and the C++
candidate issue 13 asked to measure on the same windows (`scripts/bench_local_ba.py`); `vslam run` does not use it.

Model, as `local_ba`: each stereo observation (u_l, v, u_r) of world point p from keyframe pose T_w_c is one
`GenericStereoFactor3D` (rectified pinhole fx, fy, cx, cy and baseline b; GTSAM's pose is T_w_c as ours), its
covariance that of `motion.measurement_covariance` (u_r = u_l - d shares u_l's keypoint noise, plus the disparity
noise); a mono observation (no u_r) is a `GenericProjectionFactorCal3_S2` on (u_l, v). Huber thresholds are
sqrt(CHI2_STEREO) and sqrt(CHI2_MONO) on the whitened error (GTSAM's Huber is half our cost, the same minimiser).
Fixed keyframes are `NonlinearEqualityPose3` constraints. After each round the observations whose chi2 exceeds the
95 % quantile are dropped, as solve_bundle drops them. Offsets (the disparity-offset estimation) are not modelled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.camera import StereoCamera
from vslam.mapping.local_ba import BundleProblem, observation_chi2
from vslam.tracking.motion import CHI2_MONO, CHI2_STEREO, measurement_covariance


@dataclass
class GtsamBundleResult:
    """Poses T_w_c (K, 4, 4), world points (P, 3) m, inlier mask (O,), GTSAM's iterations per round, and the
    seconds spent building the factor graphs and optimising them (wall, all rounds)."""

    poses: np.ndarray
    points: np.ndarray
    inliers: np.ndarray
    iterations: list[int]
    build_s: float
    solve_s: float


def _factor_graph(prob: BundleProblem, camera: StereoCamera, use: np.ndarray, poses: np.ndarray,
                  points: np.ndarray):
    """GTSAM's NonlinearFactorGraph of the observations `use` (O,) bool of `prob` and its Values at poses (K, 4, 4)
    and points (P, 3)."""
    import gtsam

    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    cal_stereo = gtsam.Cal3_S2Stereo(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, camera.baseline)
    cal_mono = gtsam.Cal3_S2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy)
    huber_stereo = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_STEREO)))
    huber_mono = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_MONO)))
    sigma_d = np.broadcast_to(np.asarray(prob.sigma_d, dtype=np.float64), (len(prob.kf),))
    S = measurement_covariance(prob.sigma, sigma_d, prob.stereo)  # (u_l, v, u_r) order
    graph = gtsam.NonlinearFactorGraph()
    for o in np.flatnonzero(use).tolist():
        k, p = int(prob.kf[o]), int(prob.pt[o])
        u_l, v, u_r = (float(x) for x in prob.meas[o])
        if prob.stereo[o]:
            cov = S[o][np.ix_([0, 2, 1], [0, 2, 1])]  # GTSAM's StereoPoint2 order: (u_l, u_r, v)
            noise = gtsam.noiseModel.Robust.Create(huber_stereo, gtsam.noiseModel.Gaussian.Covariance(cov))
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u_l, u_r, v), noise, X(k), L(p), cal_stereo))
        else:
            sigma = float(prob.sigma[o])
            noise = gtsam.noiseModel.Robust.Create(huber_mono, gtsam.noiseModel.Isotropic.Sigma(2, sigma))
            graph.add(gtsam.GenericProjectionFactorCal3_S2(np.array([u_l, v]), noise, X(k), L(p), cal_mono))
    values = gtsam.Values()
    for k in range(len(poses)):
        pose = gtsam.Pose3(poses[k])
        values.insert(X(k), pose)
        if prob.fixed[k]:
            graph.add(gtsam.NonlinearEqualityPose3(X(k), pose))
    for p in range(len(points)):
        values.insert(L(p), np.asarray(points[p], dtype=np.float64))
    return graph, values


def solve_bundle_gtsam(prob: BundleProblem, camera: StereoCamera, iterations: int = 8, rounds: int = 2,
                       min_gain: float = 1e-3) -> GtsamBundleResult:
    """solve_bundle's window (poses T_w_c, world points in metres, pixel measurements) solved by GTSAM's
    Levenberg-Marquardt: up to `iterations` per round, stopping once the cost falls by less than the fraction
    `min_gain`; observations above the 95 % chi2 quantile are dropped after each round."""
    import gtsam

    if prob.offset is not None:
        raise VslamError("solve_bundle_gtsam does not estimate a disparity offset: give a problem with offset None")
    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    poses, points = prob.poses.copy(), prob.points.copy()
    inl = np.ones(len(prob.kf), bool)
    delta2 = np.where(prob.stereo, CHI2_STEREO, CHI2_MONO)
    used: list[int] = []
    build_s = solve_s = 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        graph, values = _factor_graph(prob, camera, inl, poses, points)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(iterations))
        params.setRelativeErrorTol(float(min_gain))
        params.setAbsoluteErrorTol(0.0)
        t1 = time.perf_counter()
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = optimizer.optimize()
        t2 = time.perf_counter()
        build_s, solve_s = build_s + (t1 - t0), solve_s + (t2 - t1)
        used.append(int(optimizer.iterations()))
        poses = np.array([result.atPose3(X(k)).matrix() for k in range(len(poses))])
        points = np.array([result.atPoint3(L(p)) for p in range(len(points))]).reshape(-1, 3)
        chi2, _ = observation_chi2(prob, camera, poses, points)
        new_inl = chi2 <= delta2
        changed = bool(np.any(new_inl != inl))
        inl = new_inl
        if not changed:
            break
    return GtsamBundleResult(poses, points, inl, used, build_s, solve_s)
