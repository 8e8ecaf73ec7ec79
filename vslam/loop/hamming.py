"""Hamming distance matrices between packed binary descriptors (rows of 32 uint8 = 256 bits, as ORB); the
element-wise distances are the front-end's (vslam.tracking.features.hamming, hamming_pairs)."""

from __future__ import annotations

import numpy as np

from vslam.tracking.features import hamming


def pairwise_hamming(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Distance matrix (N, M) int32 between descriptors a (N, B) and b (M, B), in row chunks to bound memory."""
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    out = np.empty((len(a), len(b)), dtype=np.int32)
    step = max(1, chunk * 64 // max(1, len(b)))
    for s in range(0, len(a), step):
        out[s : s + step] = hamming(a[s : s + step, None, :], b[None, :, :])
    return out
