"""Stereo correspondences on a rectified pair: row-band ORB matching, SAD + parabola sub-pixel disparity, depth."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from vslam.tracking.features import Features
from vslam.params import StereoParams
from vslam.geometry.camera import StereoCamera

NO_MATCH_DISTANCE = 1 << 16


@dataclass
class StereoDepth:
    """Per left feature (N,): right-image column u_right (px, nan without a match), disparity (px), depth z (m,
    inf without a match), 1-sigma depth (m), `valid` (has a depth) and `far` (beyond far_baselines: rotation only)."""

    u_right: np.ndarray
    disparity: np.ndarray
    depth: np.ndarray
    depth_sigma: np.ndarray
    valid: np.ndarray
    far: np.ndarray


def band_pairs(v_query: np.ndarray, half_band: np.ndarray, v_train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (query, train) index pairs (M,) whose train row lies within +-half_band of the query row."""
    order = np.argsort(v_train, kind="stable")
    v_sorted = v_train[order]
    lo = np.searchsorted(v_sorted, v_query - half_band, side="left")
    hi = np.searchsorted(v_sorted, v_query + half_band, side="right")
    counts = hi - lo
    q = np.repeat(np.arange(len(v_query)), counts)
    start = np.repeat(lo - (np.cumsum(counts) - counts), counts)
    return q, order[start + np.arange(len(q))]


def _group_then_distance_order(group: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Stable order by group, then by distance: np.lexsort((dist, group)), but for non-negative integer
    distances below 2^20 one stable argsort of a packed int64 key (about five times faster)."""
    if (
        len(group) and np.issubdtype(dist.dtype, np.integer) and np.issubdtype(group.dtype, np.integer)
        and dist.min() >= 0 and dist.max() < (1 << 20) and group.min() >= 0 and group.max() < (1 << 42)
    ):
        return np.argsort((group.astype(np.int64) << 20) | dist.astype(np.int64), kind="stable")
    return np.lexsort((dist, group))


def best_two_sparse(q: np.ndarray, t: np.ndarray, dist: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """Per query 0..n-1: the train index with the smallest distance (-1 if none), that distance and the second
    smallest (NO_MATCH_DISTANCE when missing), from flat candidate pairs."""
    best_t = np.full(n, -1, np.int64)
    best = np.full(n, NO_MATCH_DISTANCE, np.int64)
    second = np.full(n, NO_MATCH_DISTANCE, np.int64)
    if len(q) == 0:
        return best_t, best, second
    order = _group_then_distance_order(q, dist)
    qs, ds, ts = q[order], dist[order], t[order]
    first = np.ones(len(qs), bool)
    first[1:] = qs[1:] != qs[:-1]
    fi = np.flatnonzero(first)
    best_t[qs[fi]] = ts[fi]
    best[qs[fi]] = ds[fi]
    nxt = fi + 1
    has2 = (nxt < len(qs)) & (qs[np.minimum(nxt, len(qs) - 1)] == qs[fi])
    second[qs[fi[has2]]] = ds[nxt[has2]]
    return best_t, best, second


def best_two(dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column of the smallest entry per row, that entry, and the second smallest (N,)."""
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(dist))
    best = dist[rows, j]
    masked = dist.copy()
    masked[rows, j] = NO_MATCH_DISTANCE
    return j, best, masked.min(axis=1, initial=NO_MATCH_DISTANCE)


@numba.njit(numba.int64(numba.uint64), cache=True, nogil=True)
def _popcount64(x: np.uint64) -> np.int64:
    """Set bits of a 64-bit word (SWAR)."""
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return np.int64((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@numba.njit(cache=True, nogil=True)
def hamming_words(a: np.ndarray, b: np.ndarray) -> np.int64:
    """Hamming distance (bits) of two 256-bit descriptors given as 4 uint64 words each."""
    return (_popcount64(a[0] ^ b[0]) + _popcount64(a[1] ^ b[1])
            + _popcount64(a[2] ^ b[2]) + _popcount64(a[3] ^ b[3]))


@numba.njit(
    numba.types.UniTuple(numba.int64[::1], 3)(
        numba.int64[::1], numba.int64[::1], numba.int64[::1], numba.float64[::1], numba.int64[::1],
        numba.uint64[:, ::1], numba.float64[::1], numba.int64[::1], numba.uint64[:, ::1], numba.float64,
        numba.int64, numba.int64,
    ),
    cache=True, nogil=True,
)
def _band_best_two(
    order: np.ndarray, lo: np.ndarray, hi: np.ndarray, u_q: np.ndarray, oct_q: np.ndarray, desc_q: np.ndarray,
    u_t: np.ndarray, oct_t: np.ndarray, desc_t: np.ndarray, max_d: float, max_gap: int, no_match: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query feature: among the train features order[lo:hi] (its row band, rows ascending) with disparity
    u_q - u_t in [0, max_d] px and octaves within max_gap, the one with the smallest Hamming distance of the
    descriptor words (., 4) uint64 (the first on ties; -1 if none), that distance and the second smallest
    (no_match when missing): band_pairs, the filters, hamming_pairs and best_two_sparse in one pass."""
    n = lo.shape[0]
    best_t = np.full(n, -1, np.int64)
    best = np.full(n, no_match, np.int64)
    second = np.full(n, no_match, np.int64)
    for i in range(n):
        b, s2, bt = no_match, no_match, -1
        for j in range(lo[i], hi[i]):
            t = order[j]
            d = u_q[i] - u_t[t]
            if not (d >= 0.0 and d <= max_d) or abs(oct_t[t] - oct_q[i]) > max_gap:
                continue
            h = hamming_words(desc_q[i], desc_t[t])
            if h < b:
                s2 = b
                b, bt = h, t
            elif h < s2:
                s2 = h
        best_t[i], best[i], second[i] = bt, b, s2
    return best_t, best, second


def band_best_two(
    left: Features, right: Features, half_band: np.ndarray, max_d: float, max_octave_gap: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per left feature (N,): the right feature within +-half_band rows (N,) px, disparity 0..max_d px and
    max_octave_gap octaves with the smallest Hamming distance (-1 if none), that distance and the second smallest
    (NO_MATCH_DISTANCE when missing); equal to band_pairs + hamming_pairs + best_two_sparse."""
    v_t = right.uv[:, 1]
    order = np.argsort(v_t, kind="stable")
    v_sorted = v_t[order]
    v_q = left.uv[:, 1]
    lo = np.searchsorted(v_sorted, v_q - half_band, side="left").astype(np.int64)
    hi = np.searchsorted(v_sorted, v_q + half_band, side="right").astype(np.int64)
    return _band_best_two(
        order.astype(np.int64), lo, hi, np.ascontiguousarray(left.uv[:, 0]), left.octave.astype(np.int64),
        np.ascontiguousarray(left.desc).view(np.uint64), np.ascontiguousarray(right.uv[:, 0]),
        right.octave.astype(np.int64), np.ascontiguousarray(right.desc).view(np.uint64), float(max_d),
        int(max_octave_gap), NO_MATCH_DISTANCE,
    )


def unique_train(query_idx: np.ndarray, train_idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Boolean mask keeping, for every train index used more than once, only its smallest-distance pair."""
    order = _group_then_distance_order(train_idx, dist)
    keep_sorted = np.ones(len(order), bool)
    keep_sorted[1:] = train_idx[order][1:] != train_idx[order][:-1]
    keep = np.zeros(len(order), bool)
    keep[order] = keep_sorted
    return keep


@numba.njit(
    numba.float32[:, ::1](
        numba.uint8[:, :], numba.uint8[:, :], numba.int64[::1], numba.int64[::1], numba.int64[::1],
        numba.int64, numba.int64,
    ),
    cache=True, nogil=True, fastmath=True,
)
def _zero_mean_sad(
    left_img: np.ndarray, right_img: np.ndarray, v: np.ndarray, ul: np.ndarray, ur: np.ndarray, w: int, L: int
) -> np.ndarray:
    """Zero-mean SAD (N, 2L+1) float32, grey levels, of the (2w+1)^2 left patch at integer pixel (ul, v) against
    the right patches centred at ur - L .. ur + L (all inside both images)."""
    # One float32 accumulator per offset, summed in the order LLVM vectorises (fastmath): the SADs equal the numpy
    # formulation to float32 rounding (tests/test_tracking_stereo.py), 1.6x faster than its pairwise order.
    n = v.shape[0]
    size = 2 * w + 1
    area = np.float32(size * size)
    n_off = 2 * L + 1
    sw = size + 2 * L
    sad = np.empty((n, n_off), np.float32)
    patch = np.empty((size, size), np.float32)
    strip = np.empty((size, sw), np.float32)
    cols = np.empty(sw + 1, np.float32)
    for i in range(n):
        r0 = v[i] - w
        s = np.float32(0.0)
        for a in range(size):
            for b in range(size):
                x = np.float32(left_img[r0 + a, ul[i] - w + b])
                patch[a, b] = x
                s += x
        m = s / area
        c0 = ur[i] - L - w
        for a in range(size):
            for c in range(sw):
                strip[a, c] = np.float32(right_img[r0 + a, c0 + c])
        cols[0] = np.float32(0.0)
        for c in range(sw):
            cs = np.float32(0.0)
            for a in range(size):
                cs += strip[a, c]
            cols[c + 1] = cols[c] + cs
        for o in range(n_off):
            # |(right - mean_right) - (left - mean_left)| = |right - left - (mean_right - mean_left)|
            dm = (cols[o + size] - cols[o]) / area - m
            acc = np.float32(0.0)
            for a in range(size):
                for b in range(size):
                    acc += abs(strip[a, o + b] - patch[a, b] - dm)
            sad[i, o] = acc
    return sad


def _parabola_offsets(sad: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row of SADs (N, 2L+1): the best offset's index (clipped to the interior), the parabola's sub-pixel step
    (px), whether the minimum is interior with |step| <= 1, and the best SAD."""
    n_off = 2 * L + 1
    j = np.argmin(sad, axis=1)
    interior = (j > 0) & (j < n_off - 1)
    jc = np.clip(j, 1, n_off - 2)
    r = np.arange(len(sad))
    s_m, s_0, s_p = sad[r, jc - 1], sad[r, jc], sad[r, jc + 1]
    denom = 2.0 * (s_m + s_p - 2.0 * s_0)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(denom > 0, (s_m - s_p) / denom, 0.0)
    return jc, delta, interior & (np.abs(delta) <= 1.0), s_0


def straddles_depth_edge(left_img: np.ndarray, right_img: np.ndarray, v0: np.ndarray, ul0: np.ndarray,
                         ur0: np.ndarray, half_window: int, search: int, edge_px: float) -> np.ndarray:
    """Whether the (2w+1)^2 patch at integer pixels (ul0, v0) (N,) straddles a depth edge: its left and right
    halves (square sub-patches of half width w // 2, centred w - w // 2 px either side) matched alone against the
    right image around ur0 give sub-pixel disparities more than edge_px apart (N,). A window over an occluding
    edge reads the foreground's disparity for a background point (foreground fattening): far points at such edges
    read +0.08 px at 5-10 px and +0.28 px below 5 px on the renders, measured against their exact depth."""
    h, w_img = left_img.shape
    hw = max(1, half_window // 2)
    sh = half_window - hw
    L = search
    out = np.zeros(len(v0), bool)
    inside = ((v0 - hw >= 0) & (v0 + hw < h) & (ul0 - sh - hw >= 0) & (ul0 + sh + hw < w_img)
              & (ur0 - sh - hw - L >= 0) & (ur0 + sh + hw + L < w_img))
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return out
    d = []
    valid = np.ones(len(idx), bool)
    for shift in (-sh, sh):
        sad = _zero_mean_sad(left_img, right_img, v0[idx], ul0[idx] + shift, ur0[idx] + shift, hw, L)
        jc, delta, good, _ = _parabola_offsets(sad, L)
        d.append((jc - L) + delta)
        valid &= good
    out[idx] = valid & (np.abs(d[0] - d[1]) > edge_px)
    return out


def subpixel_right_column(
    left_img: np.ndarray, right_img: np.ndarray, u_left: np.ndarray, v: np.ndarray, u_right: np.ndarray,
    half_window: int, search: int, distinct_ratio: float = 0.0, edge_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refined right columns (N,) px by zero-mean SAD over a (2w+1)^2 level-0 patch and a parabola through the
    best three offsets; also the left columns the patch was centred on (N,) and a success mask (N,).
    `distinct_ratio` > 0 also rejects a match whose best SAD is above that share of the lowest one 2 px or more
    away (a flat cost along the row: a patch without texture across it, or a repeated one); edge_px > 0: patches
    whose halves disagree by more than that are no success (straddles_depth_edge)."""
    h, w_img = left_img.shape
    w, L = half_window, search
    ul0 = np.rint(u_left).astype(np.int64)
    v0 = np.rint(v).astype(np.int64)
    ur0 = np.rint(u_right).astype(np.int64)
    inside = (
        (v0 - w >= 0) & (v0 + w < h) & (ul0 - w >= 0) & (ul0 + w < w_img) & (ur0 - w - L >= 0) & (ur0 + w + L < w_img)
    )
    refined = np.full(len(u_left), np.nan)
    ok = np.zeros(len(u_left), bool)
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return refined, ul0.astype(np.float64), ok
    sad = _zero_mean_sad(left_img, right_img, v0[idx], ul0[idx], ur0[idx], w, L)
    jc, delta, good, s_0 = _parabola_offsets(sad, L)
    if distinct_ratio > 0.0:  # (jc is the argmin wherever good: an interior minimum)
        away = np.abs(np.arange(2 * L + 1)[None, :] - jc[:, None]) >= 2
        good &= s_0 <= distinct_ratio * np.where(away, sad, np.inf).min(axis=1)
    # Matches whose best SAD is far above the typical one are patch-level mismatches.
    if good.any():
        good &= s_0 <= 2.1 * np.median(s_0[good])
    refined[idx] = ur0[idx] + (jc - L) + delta
    if edge_px > 0 and good.any():
        g = np.flatnonzero(good)
        good[g] &= ~straddles_depth_edge(left_img, right_img, v0[idx[g]], ul0[idx[g]], ur0[idx[g]], w, L, edge_px)
    ok[idx] = good
    return refined, ul0.astype(np.float64), ok


def match_stereo(
    left: Features, right: Features, left_img: np.ndarray, right_img: np.ndarray,
    camera: StereoCamera, params: StereoParams, scales: np.ndarray,
) -> StereoDepth:
    """Depth of each left feature from its right-image match along the (rectified) row band."""
    if len(left) == 0 or len(right) == 0:
        return depth_from_disparity(np.full(len(left), np.nan), np.full(len(left), np.nan), camera, params)
    max_d = params.max_disparity_px or camera.bf / params.min_depth
    best_t, best, second = band_best_two(
        left, right, params.row_tolerance * scales[left.octave], max_d, params.max_octave_gap
    )
    q = np.flatnonzero((best_t >= 0) & (best <= params.max_hamming) & (best < params.ratio * second))
    t = best_t[q]
    keep = unique_train(q, t, best[q])
    q, t = q[keep], t[keep]
    ur, ul0, good = subpixel_right_column(
        left_img, right_img, left.uv[q, 0], left.uv[q, 1], right.uv[t, 0],
        params.subpixel_half_window, params.subpixel_search, edge_px=params.edge_check_px,
    )
    return refined_depth(left.uv[:, 0], q, ul0, ur, good, max_d, camera, params)


def refined_depth(u_left: np.ndarray, q: np.ndarray, ul0: np.ndarray, ur: np.ndarray, good: np.ndarray,
                  max_d: float, camera: StereoCamera, params: StereoParams) -> StereoDepth:
    """StereoDepth of the N features at left columns u_left (N,) px from the refinement of features q: the left
    patch columns ul0, right columns ur (px) and success `good` (each len(q)); a disparity outside
    [params.min_disparity_px, max_d] px is no match."""
    u_right = np.full(len(u_left), np.nan)
    disparity = np.full(len(u_left), np.nan)
    disp = ul0 - ur
    good = good & (disp >= params.min_disparity_px) & (disp <= max_d)
    q = q[good]
    disparity[q] = disp[good]
    # The measurement keeps the disparity; the right column is expressed at the keypoint's own left column.
    u_right[q] = u_left[q] - disp[good]
    return depth_from_disparity(u_right, disparity, camera, params)


def depth_from_disparity(
    u_right: np.ndarray, disparity: np.ndarray, camera: StereoCamera, params: StereoParams
) -> StereoDepth:
    """StereoDepth from right columns and disparities (N,) px (nan: no match): z = fx b / d (m), its first-order
    sigma, validity and the far flag (beyond params.far_baselines)."""
    valid = np.isfinite(disparity)
    depth = np.full(len(disparity), np.inf)
    depth[valid] = camera.bf / disparity[valid]
    sigma = np.full(len(disparity), np.inf)
    # First-order propagation of disparity noise: dz = z^2 / (f b) dd.
    sigma[valid] = depth[valid] ** 2 / camera.bf * params.disparity_sigma_px
    far = valid & (depth > params.far_baselines * camera.baseline)
    return StereoDepth(u_right, disparity, depth, sigma, valid, far)


def correct_depth(depth: StereoDepth, delta: float | np.ndarray, camera: StereoCamera, params: StereoParams,
                  per_u: float = 0.0) -> StereoDepth:
    """Stereo depths with delta (px, one for all or one per feature) + per_u (u - cx) px added to every disparity (u
    the left column px, per_u px per px):
    u_right' = u_right - that, z = fx b / d', its sigma, validity (d' >= params.min_disparity_px) and far flag
    (beyond params.far_baselines) recomputed."""
    if (np.ndim(delta) == 0 and delta == 0.0 and per_u == 0.0) or len(depth.disparity) == 0:
        return depth
    # The left column is u_right + disparity (nan where there is no match: masked below).
    step = delta if per_u == 0.0 else delta + per_u * (depth.u_right + depth.disparity - camera.cx)
    d = depth.disparity + step
    valid = depth.valid & (d >= params.min_disparity_px)
    return depth_from_disparity(np.where(valid, depth.u_right - step, np.nan), np.where(valid, d, np.nan), camera,
                                params)


def point_is_far(pos: np.ndarray, T_w_c: np.ndarray, camera: StereoCamera, params: StereoParams) -> np.ndarray:
    """Far flags (M,) of world points pos (M, 3) m by their own depth in the camera T_w_c (beyond
    params.far_baselines baselines), not by a measured disparity: the stereo.far_by_point_depth rule. A flag taken
    from the measurement keeps a point's disparity only when its noise read it large, near the threshold a
    disparity biased high (tests/test_tracking_far_selection.py)."""
    z = (pos - T_w_c[:3, 3]) @ T_w_c[:3, 2]
    return z > params.far_baselines * camera.baseline
