"""Data association of map points with the features of a new left image: projection-guided or brute force."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from vslam.tracking.features import Features
from vslam.params import TrackingParams
from vslam.tracking.stereo_matching import NO_MATCH_DISTANCE, hamming_words, unique_train
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse


_GRID_CELL_PX = 8.0  # cell of the projection search grid (8-32 px measured: 8 fastest, by 15 %)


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
    chosen = np.zeros(bins, bool)
    chosen[top] = True
    return chosen[b]


@numba.njit(cache=True, nogil=True)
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
            h = hamming_words(desc_q[i], desc[f])
            if h < b:
                s2 = b
                b, bf = h, f
            elif h < s2:
                s2 = h
        best_f[i], best[i], second[i] = bf, b, s2
    return best_f, best, second


@numba.njit(
    numba.types.Tuple((numba.float64[:, ::1], numba.int64[:, ::1], numba.bool_[::1]))(
        numba.float64[:, :], numba.float64[::1], numba.float64[:, :], numba.int64, numba.float64,
    ),
    cache=True, nogil=True,
)
def _grid_nearest(
    uv_q: np.ndarray, bound: np.ndarray, feat_uv: np.ndarray, k: int, cell: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query pixel (Q, 2): the k features (N, 2) px nearest in Chebyshev distance below its bound (Q,) px,
    nearest first and ties by index (distances (Q, k), inf and index N when missing, as cKDTree.query(p=inf,
    distance_upper_bound) returns them), from a grid of `cell` px; and a mask of the queries whose k-th and
    (k+1)-th nearest are equally far (where a k-d tree may keep the other one)."""
    nq = uv_q.shape[0]
    n = feat_uv.shape[0]
    dist = np.full((nq, k), np.inf)
    cand = np.full((nq, k), n, np.int64)
    ambiguous = np.zeros(nq, np.bool_)
    if n == 0:
        return dist, cand, ambiguous
    x0, y0 = feat_uv[0, 0], feat_uv[0, 1]
    x1, y1 = x0, y0
    for f in range(n):
        x0 = min(x0, feat_uv[f, 0])
        x1 = max(x1, feat_uv[f, 0])
        y0 = min(y0, feat_uv[f, 1])
        y1 = max(y1, feat_uv[f, 1])
    nx = int((x1 - x0) / cell) + 1
    ny = int((y1 - y0) / cell) + 1
    cid = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for f in range(n):
        cid[f] = min(int((feat_uv[f, 1] - y0) / cell), ny - 1) * nx + min(int((feat_uv[f, 0] - x0) / cell), nx - 1)
        start[cid[f] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    # Features in row-major cell order (ascending index inside a cell), so a row of cells is one contiguous range.
    fill = start[:-1].copy()
    fu, fv, fidx = np.empty(n), np.empty(n), np.empty(n, np.int64)
    for f in range(n):
        j = fill[cid[f]]
        fu[j], fv[j], fidx[j] = feat_uv[f, 0], feat_uv[f, 1], f
        fill[cid[f]] += 1
    kk = k + 1  # one more than asked, to see a tie at the k-th place
    bd = np.empty(kk)
    bc = np.empty(kk, np.int64)
    for i in range(nq):
        u, v, b = uv_q[i, 0], uv_q[i, 1], bound[i]
        if not (u == u and v == v):
            continue
        lo_x = max(int(np.floor((u - b - x0) / cell)), 0)
        hi_x = min(int(np.floor((u + b - x0) / cell)), nx - 1)
        lo_y = max(int(np.floor((v - b - y0) / cell)), 0)
        hi_y = min(int(np.floor((v + b - y0) / cell)), ny - 1)
        if lo_x > hi_x:
            continue
        m = 0
        for cy in range(lo_y, hi_y + 1):
            for j in range(start[cy * nx + lo_x], start[cy * nx + hi_x + 1]):
                d = max(abs(fu[j] - u), abs(fv[j] - v))
                if not d < b:
                    continue
                f = fidx[j]
                if m == kk and (d > bd[kk - 1] or (d == bd[kk - 1] and f > bc[kk - 1])):
                    continue
                p = m if m < kk else kk - 1
                while p > 0 and (bd[p - 1] > d or (bd[p - 1] == d and bc[p - 1] > f)):
                    bd[p] = bd[p - 1]
                    bc[p] = bc[p - 1]
                    p -= 1
                bd[p] = d
                bc[p] = f
                if m < kk:
                    m += 1
        for p in range(min(m, k)):
            dist[i, p] = bd[p]
            cand[i, p] = bc[p]
        ambiguous[i] = m == kk and bd[k] == bd[k - 1]
    return dist, cand, ambiguous


def match_by_projection(
    uv_pred: np.ndarray, octave_pred: np.ndarray, desc: np.ndarray, angle: np.ndarray, features: Features,
    radius: float, scales: np.ndarray, params: TrackingParams, k: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (point row (P,), feature index (P,)): for each predicted pixel, the feature within radius * scale of
    the predicted octave with the closest descriptor, passing the Hamming threshold, the ratio test, octave
    consistency (+-1), one point per feature, and orientation consistency."""
    if len(uv_pred) == 0 or len(features) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    r = radius * scales[octave_pred]
    k = min(k, len(features))
    # The k nearest features below each point's radius (Chebyshev distance, ties by feature index), from a grid.
    dist_px, cand, _ = _grid_nearest(
        np.ascontiguousarray(uv_pred, np.float64), np.ascontiguousarray(r, np.float64),
        np.ascontiguousarray(features.uv, np.float64), k, _GRID_CELL_PX,
    )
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
