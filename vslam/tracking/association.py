"""Data association of map points with the features of a new left image: projection-guided or brute force."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree

from vslam.tracking.features import Features
from vslam.params import TrackingParams
from vslam.tracking.stereo_matching import NO_MATCH_DISTANCE, _popcount64, unique_train
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse


@dataclass
class Projection:
    """Map points seen from a pose: which of the given ids are in view (mask), their pixels (M, 2), camera-frame
    depths (M,) and predicted pyramid octave (M,)."""

    in_view: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    octave: np.ndarray


def project_points(
    pos_w: np.ndarray, T_w_c: np.ndarray, camera: StereoCamera, ref_distance: np.ndarray, ref_octave: np.ndarray,
    scale_factor: float, n_levels: int, margin: float = 0.0,
) -> Projection:
    """Project world points (M, 3) into the left image at pose T_w_c; in_view requires z > 0.1 m and the pixel
    inside the image; the octave is predicted from the distance ratio to the reference observation."""
    T_c_w = se3_inverse(T_w_c)
    X = pos_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = camera.project(X)
    in_view = (
        (z > 0.1) & (uv[:, 0] >= -margin) & (uv[:, 0] < camera.width + margin)
        & (uv[:, 1] >= -margin) & (uv[:, 1] < camera.height + margin)
    )
    dist = np.linalg.norm(X, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        octave = ref_octave + np.log(np.maximum(ref_distance, 1e-6) / np.maximum(dist, 1e-6)) / np.log(scale_factor)
    octave = np.clip(np.rint(np.nan_to_num(octave)), 0, n_levels - 1).astype(np.int32)
    return Projection(in_view, uv, z, octave)


def orientation_consistent(angle_a: np.ndarray, angle_b: np.ndarray, bins: int, keep: int) -> np.ndarray:
    """Mask of matches whose keypoint-angle change (degrees) falls in one of the `keep` most common histogram bins."""
    if len(angle_a) == 0:
        return np.zeros(0, bool)
    rot = np.mod(angle_b - angle_a, 360.0)
    b = np.minimum((rot * bins / 360.0).astype(np.int64), bins - 1)
    counts = np.bincount(b, minlength=bins)
    top = np.argsort(-counts, kind="stable")[:keep]
    # As in ORB-SLAM: a secondary bin must hold at least a tenth of the main bin to count.
    top = top[counts[top] >= 0.1 * counts[top[0]]]
    return np.isin(b, top)


@numba.njit(cache=True)
def _candidates_best_two(
    cand: np.ndarray, dist_px: np.ndarray, radius: np.ndarray, octave_q: np.ndarray, desc_q: np.ndarray,
    octave: np.ndarray, desc: np.ndarray, no_match: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query row of candidates (Q, k) nearest first with their pixel distances (Q, k): among those within the
    query's radius (Q,) px and one octave of its own (Q,), the one with the smallest Hamming distance between the
    descriptor words (Q, 4) / (N, 4) uint64 (the first on ties; -1 if none), that distance and the second smallest
    (no_match when missing)."""
    nq, k = cand.shape
    best_f = np.full(nq, -1, np.int64)
    best = np.full(nq, no_match, np.int64)
    second = np.full(nq, no_match, np.int64)
    for i in range(nq):
        b, s2, bf = no_match, no_match, -1
        for j in range(k):
            if not dist_px[i, j] <= radius[i]:
                continue
            f = cand[i, j]
            if abs(octave[f] - octave_q[i]) > 1:
                continue
            h = (_popcount64(desc_q[i, 0] ^ desc[f, 0]) + _popcount64(desc_q[i, 1] ^ desc[f, 1])
                 + _popcount64(desc_q[i, 2] ^ desc[f, 2]) + _popcount64(desc_q[i, 3] ^ desc[f, 3]))
            if h < b:
                s2 = b
                b, bf = h, f
            elif h < s2:
                s2 = h
        best_f[i], best[i], second[i] = bf, b, s2
    return best_f, best, second


def match_by_projection(
    uv_pred: np.ndarray, octave_pred: np.ndarray, desc: np.ndarray, angle: np.ndarray, features: Features,
    radius: float, scales: np.ndarray, params: TrackingParams, tree: cKDTree | None = None, k: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (point row (P,), feature index (P,)): for each predicted pixel, the feature within radius * scale of
    the predicted octave with the closest descriptor, passing the Hamming threshold, the ratio test, octave
    consistency (+-1), one point per feature, and orientation consistency."""
    if len(uv_pred) == 0 or len(features) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tree = tree or cKDTree(features.uv)
    r = radius * scales[octave_pred]
    k = min(k, len(features))
    dist_px = np.empty((len(uv_pred), k))
    cand = np.empty((len(uv_pred), k), np.int64)
    # One query per predicted octave with that octave's radius as the bound: most points are at low octaves, and
    # a bound of the largest radius (x1.2^7) makes the tree search several times slower for the same result.
    for o in np.unique(octave_pred):
        sel = np.flatnonzero(octave_pred == o)
        d_o, c_o = tree.query(uv_pred[sel], k=k, distance_upper_bound=float(radius * scales[o]), p=np.inf)
        dist_px[sel] = np.asarray(d_o).reshape(len(sel), k)
        cand[sel] = np.asarray(c_o).reshape(len(sel), k)
    # Octave check, Hamming distances and the best two per point in one compiled pass over the candidates.
    best_f, best, second = _candidates_best_two(
        cand, dist_px, r, np.ascontiguousarray(octave_pred, dtype=np.int64), np.ascontiguousarray(desc).view(np.uint64),
        np.ascontiguousarray(features.octave, dtype=np.int64), np.ascontiguousarray(features.desc).view(np.uint64),
        NO_MATCH_DISTANCE,
    )
    rows = np.flatnonzero((best_f >= 0) & (best <= params.max_hamming) & (best < params.ratio * second))
    feat = best_f[rows]
    keep = unique_train(rows, feat, best[rows])
    rows, feat = rows[keep], feat[keep]
    keep = orientation_consistent(angle[rows], features.angle[feat], params.orientation_bins, params.orientation_keep)
    return rows[keep], feat[keep]


def match_brute_force(desc: np.ndarray, features: Features, params: TrackingParams) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (point row, feature index) by descriptor alone (OpenCV brute force, k=2, ratio test, one-to-one)."""
    if len(desc) < 2 or len(features) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = matcher.knnMatch(desc, features.desc, k=2)
    arr = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2])
    if len(arr) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    good = (arr[:, 2] <= params.max_hamming) & (arr[:, 2] < params.ratio * arr[:, 3])
    rows, feat, d = arr[good, 0].astype(np.int64), arr[good, 1].astype(np.int64), arr[good, 2]
    keep = unique_train(rows, feat, d)
    return rows[keep], feat[keep]
