"""Geometric verification of a loop candidate: descriptor matching, PnP RANSAC, two-view stereo refinement.

Frames: keyframe i is the older candidate, j the query. T_ij (4x4) maps query-camera coordinates to
candidate-camera coordinates, T_ij ≈ X_i^-1 X_j. Tangent order [rotation, translation], right perturbation
T_ij · Exp(δ), the same as the pose-graph edges of vslam.backend, so the information matrix fits them unchanged.

The refinement is local mapping's bundle adjustment (mapping.local_ba.solve_bundle) on two keyframes: the
candidate fixed at the identity (its camera frame is the world), the query free at T_ij, and every match a point
seen as a stereo measurement (u_left, v, u_right) in both, without u_right where a keyframe has no depth for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.loop.hamming import NO_MATCH, FeatureGroups, group_best_two
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import make_pose, se3_inverse
from vslam.mapping.local_ba import BundleProblem, observation_chi2, pose_information, solve_bundle
from vslam.tracking.motion import ransac_order


@dataclass(frozen=True)
class KeyframeFeatures:
    """Features of one keyframe: left-image pixels (N, 2), ORB descriptors (N, 32) uint8 and points (N, 3)
    in its own camera frame, metres, NaN where the feature has no stereo depth."""

    kf_id: int
    keypoints_uv: np.ndarray
    descriptors: np.ndarray
    points_c: np.ndarray

    @property
    def has_depth(self) -> np.ndarray:
        """Boolean mask (N,) of features with a finite 3-D point in front of the camera."""
        p = self.points_c
        return np.isfinite(p).all(axis=1) & (p[:, 2] > 0)


@dataclass(frozen=True)
class RelativePose:
    """A verified relative pose T_ij with its 6x6 information ([rotation, translation]), the PnP inlier count,
    the matches consistent after refinement, and their RMS stereo reprojection error in pixels."""

    T_ij: np.ndarray
    information: np.ndarray
    pnp_inliers: int
    inliers: int
    rms_px: float


def _one_to_one(q: np.ndarray, t: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep, for each train index, only its closest query (matches given as parallel arrays)."""
    order = np.lexsort((d, t))
    first = np.r_[True, t[order][1:] != t[order][:-1]][: len(order)]
    keep = order[first]
    return q[keep], t[keep]


def match_descriptors(
    desc_query: np.ndarray,
    desc_train: np.ndarray,
    ratio: float,
    max_distance: int,
    groups_query: np.ndarray | FeatureGroups | None = None,
    groups_train: np.ndarray | FeatureGroups | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (query (M,), train (M,)) of one-to-one Hamming matches passing Lowe's ratio test.

    With group labels (vocabulary nodes, see BinaryVocabulary.assign) a query feature is compared only with the
    train features of its own group, as DBoW2/ORB-SLAM do: about n_groups times fewer distances than brute force.
    """
    if len(desc_query) == 0 or len(desc_train) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if groups_query is None or groups_train is None:
        knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_query, desc_train, k=2)
        pairs = np.array(
            [(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2],
            dtype=np.float64,
        ).reshape(-1, 4)
        q, t, d1, d2 = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64), pairs[:, 2], pairs[:, 3]
    else:
        t, d1, d2 = group_best_two(desc_query, groups_query, desc_train, groups_train)
        q = np.flatnonzero(t >= 0)
        t, d1, d2 = t[q], d1[q].astype(np.float64), d2[q].astype(np.float64)
        d2[d2 >= NO_MATCH] = np.inf
    good = (d1 <= max_distance) & (d1 < ratio * d2)
    return _one_to_one(q[good], t[good], d1[good])


RANSAC_CONFIDENCE = 0.999
_EPNP_SAMPLE = 5  # points per OpenCV EPnP RANSAC hypothesis


def pnp_ransac_iterations(n_matches: int, min_inliers: int, cap: int) -> int:
    """RANSAC iterations (at most `cap`) that find, with RANSAC_CONFIDENCE, a pose supported by min_inliers of
    n_matches: any acceptable loop has an inlier ratio >= min_inliers / n_matches. (OpenCV stops earlier by itself
    once it has a good model; this bounds the search when there is none, as for every candidate on KITTI raw 0001.)"""
    w = min(1.0, min_inliers / max(n_matches, 1))
    p_clean = w**_EPNP_SAMPLE
    if p_clean >= 1.0:
        return 1
    n = np.log(1.0 - RANSAC_CONFIDENCE) / np.log1p(-p_clean)
    return int(min(cap, max(1, np.ceil(n))))


def translation_std(information: np.ndarray) -> float:
    """Largest standard deviation (m) of the translation part of a 6x6 [rotation, translation] information."""
    try:
        cov = np.linalg.inv(information)[3:, 3:]
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov + cov.T)).max(), 0.0)))


def stereo_measurements(uv: np.ndarray, points_c: np.ndarray, camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
    """(measurements (N, 3) = (u, v, u_right) px, has_depth (N,)) from pixels (N, 2) and camera points (N, 3) m;
    u_right = u - fx·b/z where the point is finite and in front, else nan."""
    z = points_c[:, 2].astype(np.float64)
    has = np.isfinite(points_c).all(axis=1) & (z > 0)
    u = uv[:, 0].astype(np.float64)
    u_right = np.where(has, u - camera.bf / np.where(has, z, 1.0), np.nan)
    return np.c_[u, uv[:, 1].astype(np.float64), u_right], has


def two_view_problem(
    T_ij: np.ndarray, Y: np.ndarray, m_i: np.ndarray, has_i: np.ndarray, m_j: np.ndarray, has_j: np.ndarray,
    pixel_sigma: float,
) -> BundleProblem:
    """The bundle problem of N matches: keyframe 0 the candidate (fixed, identity), 1 the query (T_ij), points Y
    (N, 3) m in the candidate frame, stereo measurements m_i, m_j (N, 3) px with depth flags has_i, has_j (N,).
    Keypoint noise pixel_sigma px on u and v, disparity noise sqrt(2)·pixel_sigma (two such u measurements)."""
    n = len(Y)
    idx = np.arange(n)
    return BundleProblem(
        np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)], np.r_[idx, idx], np.r_[m_i, m_j], np.r_[has_i, has_j],
        np.full(2 * n, float(pixel_sigma)), np.sqrt(2.0) * pixel_sigma, np.stack([np.eye(4), T_ij]),
        np.asarray(Y, dtype=np.float64), np.array([True, False]),
    )


def _consistent(prob: BundleProblem, camera: StereoCamera, px: float, pixel_sigma: float) -> np.ndarray:
    """Mask (N,) of the matches of a two-view problem whose observations in both keyframes lie within the
    chi-square 95 % threshold scaled so that a 2-D residual may reach px (a stereo one px·sqrt(7.81/5.99)),
    with the point in front of the query camera."""
    chi2, z = observation_chi2(prob, camera, prob.poses, prob.points)
    scaled = chi2 * (5.99 * pixel_sigma**2 / px**2)
    ok = scaled < np.where(prob.stereo, 7.81, 5.99)
    n = len(prob.points)
    return ok[:n] & ok[n:] & (z[n:] > 0)


def _rms_px(prob: BundleProblem, camera: StereoCamera) -> float:
    """RMS stereo reprojection error (px) of a two-view problem's observations (u_right only where measured)."""
    Y, T = prob.points, prob.poses[1]
    pred = np.r_[camera.project_stereo(Y), camera.project_stereo((Y - T[:3, 3]) @ T[:3, :3])]
    r = np.where(np.c_[np.ones((len(pred), 2), bool), prob.stereo], pred - prob.meas, 0.0)
    return float(np.sqrt(np.mean(np.square(r))))


def verify_relative_pose(
    query: KeyframeFeatures,
    cand: KeyframeFeatures,
    camera: StereoCamera,
    ratio: float = 0.8,
    max_hamming: int = 64,
    min_inliers: int = 40,
    reprojection_px: float = 2.0,
    pixel_sigma: float = 1.0,
    max_translation: float = 10.0,
    max_translation_std: float = 0.15,
    ransac_iterations: int = 300,
    seed: int = 0,
    groups: tuple[np.ndarray | FeatureGroups, np.ndarray | FeatureGroups] | None = None,
) -> RelativePose | None:
    """Relative pose T_ij (query j -> candidate i camera) if the candidate is geometrically consistent, else None.

    PnP RANSAC from the candidate's 3-D points to the query pixels gives the initial pose and rejects outliers;
    the bundle adjustment of the two keyframes (solve_bundle) over every match with depth in either keyframe
    then refines it, and its marginal information of T_ij (calibrated by pixel_sigma) weighs the loop edge.
    Rejected: too few inliers, a translation above max_translation (m), or a pose the matches leave poorly
    determined (largest translation standard deviation from the information above max_translation_std, m),
    as when every inlier lies on one distant facade and a sideways shift looks like a small rotation.
    `groups` = (query groups, candidate groups) restricts matching to features of the same vocabulary node.
    """
    K = camera.K
    gq, gc = (None, None) if groups is None else groups
    qi, ci = match_descriptors(query.descriptors, cand.descriptors, ratio, max_hamming, gq, gc)
    with_3d = cand.has_depth[ci]
    n_3d = int(with_3d.sum())
    if n_3d < max(min_inliers, 6):
        return None
    # RANSAC sampling: same input and seed, same pose (motion.ransac_order; seed 0: OpenCV's own sequence)
    order = ransac_order(n_3d, seed)
    obj = cand.points_c[ci[with_3d]][order].astype(np.float64)
    img = query.keypoints_uv[qi[with_3d]][order].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, K, None,
        iterationsCount=pnp_ransac_iterations(n_3d, min_inliers, ransac_iterations),
        reprojectionError=reprojection_px, confidence=RANSAC_CONFIDENCE, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    T = se3_inverse(make_pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))  # PnP gives T_ji (candidate -> query)

    m_i, has_i = stereo_measurements(cand.keypoints_uv[ci], cand.points_c[ci], camera)
    m_j, has_j = stereo_measurements(query.keypoints_uv[qi], query.points_c[qi], camera)
    use = has_i | has_j  # a match needs depth in at least one keyframe to fix its point
    P_j = query.points_c[qi].astype(np.float64)
    Y = np.where(has_i[:, None], cand.points_c[ci].astype(np.float64), 0.0)

    sel = np.zeros(len(qi), bool)
    sel[np.flatnonzero(with_3d)[order[inl.reshape(-1)]]] = True
    # Refine on the current inliers, re-select the consistent matches at the refined pose, and refine again.
    for _ in range(4):
        prob = two_view_problem(T, Y[sel], m_i[sel], has_i[sel], m_j[sel], has_j[sel], pixel_sigma)
        res = solve_bundle(prob, camera, iterations=10, min_gain=1e-6)
        T, Y[sel] = res.poses[1], res.points
        fresh = ~sel & ~has_i  # points without candidate depth start from the query's stereo point
        Y[fresh] = P_j[fresh] @ T[:3, :3].T + T[:3, 3]
        new_sel = use & _consistent(two_view_problem(T, Y, m_i, has_i, m_j, has_j, pixel_sigma), camera,
                                    reprojection_px, pixel_sigma)
        if new_sel.sum() < min_inliers:
            return None
        if np.array_equal(new_sel, sel):
            break
        sel = new_sel
    if sel.sum() < min_inliers or np.linalg.norm(T[:3, 3]) > max_translation:
        return None
    info = pose_information(prob, res, camera)  # whitened by pixel_sigma: marginal Hessian / pixel_sigma^2
    if translation_std(info) > max_translation_std:
        return None
    rms = _rms_px(two_view_problem(T, Y[sel], m_i[sel], has_i[sel], m_j[sel], has_j[sel], pixel_sigma), camera)
    return RelativePose(T, info, len(inl), int(sel.sum()), rms)
