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


_RESPONSE, _OCTAVE, _ANGLE = attrgetter("response"), attrgetter("octave"), attrgetter("angle")


class OrbExtractor:
    """ORB (OpenCV) on an image pyramid with FAST-score ranking and grid bucketing."""

    def __init__(self, params: FeatureParams):
        self.params = params
        p = params
        self._orb = cv2.ORB_create(
            nfeatures=int(p.n_features * p.pool_factor),
            scaleFactor=p.scale_factor,
            nlevels=p.n_levels,
            edgeThreshold=p.edge_threshold,
            fastThreshold=p.fast_threshold_low,
            scoreType=cv2.ORB_FAST_SCORE,
            patchSize=p.patch_size,
        )
        self.scales = pyramid_scales(p)

    def extract(self, image: np.ndarray) -> Features:
        """Bucketed ORB features of a uint8 grey image (positions in level-0 pixels)."""
        # Detect the candidate pool, bucket, then describe only the kept ones (about a third cheaper than
        # describing the whole pool).
        kps = self._orb.detect(image, None)
        if not kps:
            return Features.empty()
        h, w = image.shape[:2]
        p = self.params
        # Positions come out in one C++ call; the other attributes need one pass over the cv2.KeyPoint objects
        # per attribute (map(attrgetter) into np.fromiter: no intermediate tuples, a quarter faster than a generator).
        uv = cv2.KeyPoint_convert(kps).astype(np.float64)
        response = np.fromiter(map(_RESPONSE, kps), np.float64, len(kps))
        idx = bucket_select(uv, response, w, h, p.cell_size, p.n_features, p.fast_threshold)
        kept, desc = self._orb.compute(image, [kps[i] for i in idx.tolist()])
        if not kept or desc is None:
            return Features.empty()
        n = len(kept)
        octave = np.fromiter(map(_OCTAVE, kept), np.int32, n)
        # OpenCV scales a level-L position by s^L only; the level image is a linear resize (pixel centres at
        # integers: x_0 = (x_L + 0.5) s^L - 0.5), so the level-0 position is x_L s^L + (s^L - 1) / 2. Without this,
        # coarse-octave keypoints sit up to 1.3 px (level 7) off towards the origin, in u and v.
        uv = cv2.KeyPoint_convert(kept).astype(np.float64) + (0.5 * (self.scales[octave] - 1.0))[:, None]
        return Features(
            uv=uv,
            octave=octave,
            angle=np.fromiter(map(_ANGLE, kept), np.float64, n),
            response=np.fromiter(map(_RESPONSE, kept), np.float64, n),
            desc=np.ascontiguousarray(desc),
        )
