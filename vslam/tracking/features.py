"""ORB features spread over the image by grid bucketing, stored as flat numpy arrays; Hamming distances."""

from __future__ import annotations

from dataclasses import dataclass
from operator import attrgetter

import cv2
import numba
import numpy as np

from vslam.params import FeatureParams


@dataclass
class Features:
    """Keypoints of one image: pixel positions (N, 2) at level 0, octave (N,), angle in degrees (N,),
    FAST response (N,), and 32-byte ORB descriptors (N, 32) uint8."""

    uv: np.ndarray
    octave: np.ndarray
    angle: np.ndarray
    response: np.ndarray
    desc: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, idx: np.ndarray) -> "Features":
        """The features selected by an index array or boolean mask."""
        return Features(self.uv[idx], self.octave[idx], self.angle[idx], self.response[idx], self.desc[idx])

    @staticmethod
    def empty() -> "Features":
        """No features."""
        return Features(np.zeros((0, 2)), np.zeros(0, np.int32), np.zeros(0), np.zeros(0), np.zeros((0, 32), np.uint8))


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances (...) between broadcastable stacks of 32-byte descriptors (..., 32) uint8."""
    x = np.bitwise_xor(
        np.ascontiguousarray(a).view(np.uint64), np.ascontiguousarray(b).view(np.uint64)
    )
    return np.bitwise_count(x).sum(axis=-1, dtype=np.int32)


def hamming_pairs(a: np.ndarray, ia: np.ndarray, b: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Hamming distances (M,) between descriptors a[ia] and b[ib] of 32-byte stacks a, b (N, 32) uint8."""
    # Rows gathered as four uint64 words (np.take on the word view: half the time of fancy-indexing byte rows),
    # then one popcount per word.
    wa = np.take(np.ascontiguousarray(a).view(np.uint64), ia, axis=0)
    wb = np.take(np.ascontiguousarray(b).view(np.uint64), ib, axis=0)
    cnt = np.bitwise_count(np.bitwise_xor(wa, wb, out=wa), out=wa)
    return (cnt[:, 0] + cnt[:, 1] + cnt[:, 2] + cnt[:, 3]).astype(np.int32)


def bucket_select(
    uv: np.ndarray, response: np.ndarray, width: int, height: int, cell: int, n: int, strong: float
) -> np.ndarray:
    """Indices of at most n keypoints: the strongest ones of every grid cell up to an equal budget, then the
    strongest of the rest whose response >= `strong`; so weak corners (below the high FAST threshold) are kept
    only where a cell has too few strong ones."""
    if len(uv) <= n:
        return np.arange(len(uv))
    n_cols = max(1, int(np.ceil(width / cell)))
    n_rows = max(1, int(np.ceil(height / cell)))
    cx = np.clip((uv[:, 0] // cell).astype(np.int64), 0, n_cols - 1)
    cy = np.clip((uv[:, 1] // cell).astype(np.int64), 0, n_rows - 1)
    # Strongest first, ties by index (a stable sort); the rank inside a cell is then the running count per cell.
    order = np.argsort(-response, kind="stable")
    idx = _bucket_select_kernel(order, cy * n_cols + cx, n_cols * n_rows, np.ascontiguousarray(response, np.float64),
                                int(n), float(strong))
    if len(idx) > n:
        idx = np.sort(idx[np.argsort(-response[idx], kind="stable")[:n]])
    return idx


@numba.njit(
    numba.int64[::1](numba.int64[::1], numba.int64[::1], numba.int64, numba.float64[::1], numba.int64, numba.float64),
    cache=True, nogil=True,
)
def _bucket_select_kernel(
    order: np.ndarray, cell_id: np.ndarray, n_cells: int, response: np.ndarray, n: int, strong: float
) -> np.ndarray:
    """Sorted indices chosen by bucket_select from the strongest-first order (N,), cell ids (N,) and responses
    (N,): up to n // (occupied cells) per cell, then the strongest others with response >= strong up to n."""
    m = order.shape[0]
    count = np.zeros(n_cells, np.int64)
    for i in range(m):
        count[cell_id[i]] += 1
    n_occupied = 0
    for c in range(n_cells):
        if count[c] > 0:
            n_occupied += 1
    budget = max(1, n // n_occupied)
    count[:] = 0
    chosen = np.zeros(m, np.bool_)
    n_chosen = 0
    for i in range(m):
        k = order[i]
        c = cell_id[k]
        if count[c] < budget:
            count[c] += 1
            chosen[k] = True
            n_chosen += 1
    i = 0
    while n_chosen < n and i < m:
        k = order[i]
        if not chosen[k] and response[k] >= strong:
            chosen[k] = True
            n_chosen += 1
        i += 1
    return np.flatnonzero(chosen)


def pyramid_scales(params: FeatureParams) -> np.ndarray:
    """Scale of each ORB pyramid level (n_levels,) relative to level 0."""
    return params.scale_factor ** np.arange(params.n_levels)


def level_feature_quotas(n_features: int, scale_factor: float, n_levels: int) -> list[int]:
    """Candidates per pyramid level (n_levels,) as cv2.ORB splits n_features: geometric in 1 / scale_factor,
    in OpenCV's float arithmetic and rounding, the rest to the coarsest level."""
    factor = np.float32(1.0 / float(np.float32(scale_factor)))
    desired = np.float32(n_features) * (np.float32(1.0) - factor) / (
        np.float32(1.0) - np.float32(float(factor) ** n_levels))
    quotas = []
    for _ in range(n_levels - 1):
        quotas.append(int(np.rint(desired)))
        desired = np.float32(desired * factor)
    quotas.append(max(n_features - sum(quotas), 0))
    return quotas


def level_sizes(width: int, height: int, scale_factor: float, n_levels: int) -> list[tuple[int, int]]:
    """(width, height) px of each ORB pyramid level, rounded as cv2.ORB rounds them (float scale, half to even)."""
    sizes = []
    for level in range(n_levels):
        s = np.float32(1.0) / np.float32(float(np.float32(scale_factor)) ** level)
        sizes.append((int(np.rint(np.float32(width) * s)), int(np.rint(np.float32(height) * s))))
    return sizes


_RESPONSE, _ANGLE = attrgetter("response"), attrgetter("angle")


class OrbExtractor:
    """ORB (OpenCV) on an image pyramid with FAST-score ranking and grid bucketing.

    The pyramid is built once per image, as cv2.ORB builds it (each level a linear-exact resize of the one before),
    and every level is detected and described by a one-level cv2.ORB; cv2.ORB's own detect and compute would
    each build it again. Keypoints, angles, responses and descriptors are those of one multi-level cv2.ORB
    (tests/test_tracking_features.py), down to its float rounding of level sizes and positions."""

    def __init__(self, params: FeatureParams):
        self.params = params
        p = params
        self._quotas = level_feature_quotas(int(p.n_features * p.pool_factor), p.scale_factor, p.n_levels)
        self._levels = [
            cv2.ORB_create(nfeatures=max(q, 1), scaleFactor=p.scale_factor, nlevels=1, edgeThreshold=p.edge_threshold,
                           fastThreshold=p.fast_threshold_low, scoreType=cv2.ORB_FAST_SCORE, patchSize=p.patch_size)
            for q in self._quotas
        ]
        self.scales = pyramid_scales(p)
        # cv2.ORB's level scales: its float scale factor to the power L, rounded to float.
        self._scales32 = np.array([float(np.float32(p.scale_factor)) ** k for k in range(p.n_levels)], np.float32)

    def _pyramid(self, image: np.ndarray) -> list[np.ndarray]:
        """The grey pyramid levels of `image` (level 0 is the image itself)."""
        h, w = image.shape[:2]
        levels = [image]
        for size in level_sizes(w, h, self.params.scale_factor, self.params.n_levels)[1:]:
            if min(size) <= 2 * self.params.edge_threshold:  # no keypoint fits inside the border any more
                break
            levels.append(cv2.resize(levels[-1], size, interpolation=cv2.INTER_LINEAR_EXACT))
        return levels

    def extract(self, image: np.ndarray) -> Features:
        """Bucketed ORB features of a uint8 grey image (positions in level-0 pixels)."""
        # Detect the candidate pool per level, bucket, then describe only the kept ones (about a third cheaper
        # than describing the whole pool).
        pyramid = self._pyramid(image)
        per_level = [self._levels[k].detect(im, None) if self._quotas[k] > 0 else () for k, im in enumerate(pyramid)]
        counts = [len(k) for k in per_level]
        kps = [kp for level in per_level for kp in level]
        if not kps:
            return Features.empty()
        h, w = image.shape[:2]
        p = self.params
        octave = np.repeat(np.arange(len(pyramid), dtype=np.int32), counts)
        # Positions come out in one C++ call; the other attributes need one pass over the cv2.KeyPoint objects
        # per attribute (map(attrgetter) into np.fromiter: no intermediate tuples, a quarter faster than a generator).
        response = np.fromiter(map(_RESPONSE, kps), np.float64, len(kps))
        # Level-0 positions as a multi-level cv2.ORB reports them (x_L s^L, float32), bucketed as its pool was.
        reported = (cv2.KeyPoint_convert(kps) * self._scales32[octave][:, None]).astype(np.float64)
        idx = bucket_select(reported, response, w, h, p.cell_size, p.n_features, p.fast_threshold)
        # The level image is a linear resize (pixel centres at integers: x_0 = (x_L + 0.5) s^L - 0.5), so the
        # level-0 position is x_L s^L + (s^L - 1) / 2; x_L s^L alone would put coarse-octave keypoints up to
        # 1.3 px (level 7) off towards the origin, in u and v.
        uv = reported + (0.5 * (self.scales[octave] - 1.0))[:, None]
        bounds = np.cumsum([0] + counts)
        kept_idx, descs, angles = [], [], []
        for k, im in enumerate(pyramid):
            sel = idx[(idx >= bounds[k]) & (idx < bounds[k + 1])]
            if len(sel) == 0:
                continue
            kept, desc = self._levels[k].compute(im, [kps[i] for i in sel.tolist()])
            if not kept or desc is None:
                continue
            if len(kept) < len(sel):  # compute drops a keypoint it cannot describe: find which are left
                left = {kp.pt: i for kp, i in zip((kps[i] for i in sel.tolist()), sel.tolist())}
                sel = np.array([left[kp.pt] for kp in kept], np.int64)
            kept_idx.append(sel)
            descs.append(desc)
            angles.append(np.fromiter(map(_ANGLE, kept), np.float64, len(kept)))
        if not kept_idx:
            return Features.empty()
        kept_idx = np.concatenate(kept_idx)
        return Features(
            uv=uv[kept_idx],
            octave=octave[kept_idx],
            angle=np.concatenate(angles),
            response=response[kept_idx],
            desc=np.ascontiguousarray(np.concatenate(descs)),
        )
