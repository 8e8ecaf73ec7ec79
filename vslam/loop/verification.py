"""Geometric verification of a loop candidate: descriptor matching, PnP RANSAC, Gauss-Newton pose refinement.

Frames: keyframe i is the older candidate, j the query. T_ij (4x4) maps query-camera coordinates to
candidate-camera coordinates, T_ij ≈ X_i^-1 X_j. Tangent order [rotation, translation], right perturbation
T_ij · Exp(δ), the same as the pose-graph edges of vslam.backend, so the information matrix fits them unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.geometry.se3 import make_pose, se3_exp, se3_inverse
from vslam.geometry.so3 import hat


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
    """A verified relative pose T_ij with its 6x6 information ([rotation, translation]) and inlier counts."""

    T_ij: np.ndarray
    information: np.ndarray
    inliers: int
    inliers_reverse: int
    rms_px: float


def match_descriptors(
    desc_query: np.ndarray, desc_train: np.ndarray, ratio: float, max_distance: int
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (query (M,), train (M,)) of mutual-unique Hamming matches passing Lowe's ratio test."""
    if len(desc_query) == 0 or len(desc_train) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_query, desc_train, k=2)
    pairs = np.array(
        [(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2], dtype=np.float64
    ).reshape(-1, 4)
    good = (pairs[:, 2] <= max_distance) & (pairs[:, 2] < ratio * pairs[:, 3])
    q, t, d = pairs[good, 0].astype(np.int64), pairs[good, 1].astype(np.int64), pairs[good, 2]
    # Several query features on one train feature: keep only the closest (one-to-one correspondences).
    order = np.lexsort((d, t))
    first = np.r_[True, t[order][1:] != t[order][:-1]][: len(order)]
    keep = order[first]
    return q[keep], t[keep]


def _projection_jacobian(p: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """d(u, v)/d(x, y, z) of the pinhole projection at camera points p (N, 3): shape (N, 2, 3)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    iz = 1.0 / z
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0] = fx * iz
    J[:, 0, 2] = -fx * x * iz * iz
    J[:, 1, 1] = fy * iz
    J[:, 1, 2] = -fy * y * iz * iz
    return J


def _project(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera points (N, 3)."""
    return np.c_[K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]


def reprojection_terms(
    T_ij: np.ndarray, P_i: np.ndarray, uv_j: np.ndarray, P_j: np.ndarray, uv_i: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (N, 2) px, Jacobians (N, 2, 6) w.r.t. δ in T_ij·Exp(δ), and depths (N,) of the stacked terms:
    candidate points P_i projected into the query image (uv_j), then query points P_j into the candidate (uv_i)."""
    fx, fy = K[0, 0], K[1, 1]
    R, t = T_ij[:3, :3], T_ij[:3, 3]
    # Candidate -> query: q = T^-1 P_i, and Exp(-δ) q ≈ q + [q]x ω - v.
    q = (P_i - t) @ R
    dq = np.concatenate([hat(q), np.broadcast_to(-np.eye(3), (len(q), 3, 3))], axis=2)
    # Query -> candidate: p = T Exp(δ) P_j ≈ T P_j + R (-[P_j]x ω + v).
    p = P_j @ R.T + t
    dp = np.concatenate([-R @ hat(P_j), np.broadcast_to(R, (len(p), 3, 3))], axis=2)
    pts = np.concatenate([q, p])
    r = _project(pts, K) - np.concatenate([uv_j, uv_i])
    J = _projection_jacobian(pts, fx, fy) @ np.concatenate([dq, dp])
    return r, J, pts[:, 2]


def _normal_equations(
    T: np.ndarray, terms: tuple[np.ndarray, ...], K: np.ndarray, huber_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Huber-weighted Gauss-Newton system (H = J^T W J (6, 6), g = J^T W r (6,)) at T_ij."""
    r, J, z = reprojection_terms(T, *terms, K)
    norm = np.linalg.norm(r, axis=1)
    w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12)) * (z > 0)
    return np.einsum("n,nki,nkj->ij", w, J, J), np.einsum("n,nki,nk->i", w, J, r)


def refine_relative_pose(
    T_ij: np.ndarray,
    P_i: np.ndarray,
    uv_j: np.ndarray,
    P_j: np.ndarray,
    uv_i: np.ndarray,
    K: np.ndarray,
    huber_px: float,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton (Huber IRLS) on the two-way reprojection error; returns (T_ij, Hessian J^T W J at it)."""
    terms = (P_i, uv_j, P_j, uv_i)
    T = T_ij.copy()
    for _ in range(iterations):
        H, g = _normal_equations(T, terms, K, huber_px)
        try:
            delta = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        T = T @ se3_exp(delta)
        if np.linalg.norm(delta) < 1e-10:
            break
    H, _ = _normal_equations(T, terms, K, huber_px)
    return T, H


def verify_relative_pose(
    query: KeyframeFeatures,
    cand: KeyframeFeatures,
    K: np.ndarray,
    ratio: float = 0.8,
    max_hamming: int = 64,
    min_inliers: int = 40,
    reprojection_px: float = 2.0,
    pixel_sigma: float = 1.0,
    max_translation: float = 10.0,
    ransac_iterations: int = 300,
    two_way: bool = True,
) -> RelativePose | None:
    """Relative pose T_ij (query -> candidate camera) if the candidate is geometrically consistent, else None."""
    cand_ok, query_ok = cand.has_depth, query.has_depth
    qi, ci = match_descriptors(query.descriptors, cand.descriptors, ratio, max_hamming)
    with_3d = cand_ok[ci]
    if with_3d.sum() < max(min_inliers, 6):
        return None
    obj = cand.points_c[ci[with_3d]].astype(np.float64)
    img = query.keypoints_uv[qi[with_3d]].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, K, None,
        iterationsCount=ransac_iterations, reprojectionError=reprojection_px, confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    T = se3_inverse(make_pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))  # PnP gives T_ji (candidate -> query)

    a_all = np.flatnonzero(with_3d)  # match indices usable candidate -> query
    b_all = np.flatnonzero(query_ok[qi]) if two_way else np.zeros(0, np.int64)  # usable query -> candidate

    def terms(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
        return (
            cand.points_c[ci[a]].astype(np.float64), query.keypoints_uv[qi[a]].astype(np.float64),
            query.points_c[qi[b]].astype(np.float64), cand.keypoints_uv[ci[b]].astype(np.float64),
        )

    a_idx = a_all[inl.reshape(-1)]
    b_idx = b_all[_reverse_inliers(T, query, cand, qi[b_all], ci[b_all], K, reprojection_px)]
    # Two rounds: refine on the current inliers, re-select the inliers at the refined pose, refine again.
    for _ in range(2):
        T, H = refine_relative_pose(T, *terms(a_idx, b_idx), K, huber_px=reprojection_px)
        a_idx = a_all[_forward_inliers(T, query, cand, qi[a_all], ci[a_all], K, reprojection_px)]
        b_idx = b_all[_reverse_inliers(T, query, cand, qi[b_all], ci[b_all], K, reprojection_px)]
    if len(a_idx) < min_inliers or np.linalg.norm(T[:3, 3]) > max_translation:
        return None
    r, _, _ = reprojection_terms(T, *terms(a_idx, b_idx), K)
    info = H / pixel_sigma**2
    return RelativePose(T, 0.5 * (info + info.T), len(a_idx), len(b_idx), float(np.sqrt(np.mean(r * r))))


def _forward_inliers(T, query, cand, qi, ci, K, px) -> np.ndarray:
    """Mask of matches whose candidate point reprojects into the query image within px pixels."""
    q = (cand.points_c[ci].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(_project(q, K) - query.keypoints_uv[qi], axis=1)
    return (q[:, 2] > 0) & (e < px)


def _reverse_inliers(T, query, cand, qi, ci, K, px) -> np.ndarray:
    """Mask of matches whose query point reprojects into the candidate image within px pixels."""
    p = query.points_c[qi].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(_project(p, K) - cand.keypoints_uv[ci], axis=1)
    return (p[:, 2] > 0) & (e < px)
