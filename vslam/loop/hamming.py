"""Hamming distances between packed binary descriptors (rows of 32 uint8 = 256 bits, as ORB), vectorised."""

from __future__ import annotations

import numpy as np

_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)
_HAS_BITWISE_COUNT = hasattr(np, "bitwise_count")  # numpy >= 2.0


def _as_words(d: np.ndarray) -> np.ndarray:
    """Descriptors (..., B) uint8 viewed as (..., B/8) uint64 when B is a multiple of 8 (fewer XORs)."""
    d = np.ascontiguousarray(d, dtype=np.uint8)
    if d.shape[-1] % 8 == 0:
        return d.view(np.uint64)
    return d


def hamming_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bit distances between descriptors a (..., B) and b (..., B) uint8, broadcast over leading axes."""
    x = np.bitwise_xor(_as_words(a), _as_words(b))
    if _HAS_BITWISE_COUNT:
        return np.bitwise_count(x).sum(axis=-1, dtype=np.int32)
    return _POPCOUNT8[x.view(np.uint8)].sum(axis=-1, dtype=np.int32)


def pairwise_hamming(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Distance matrix (N, M) int32 between descriptors a (N, B) and b (M, B), in row chunks to bound memory."""
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    out = np.empty((len(a), len(b)), dtype=np.int32)
    step = max(1, chunk * 64 // max(1, len(b)))
    for s in range(0, len(a), step):
        out[s : s + step] = hamming_distance(a[s : s + step, None, :], b[None, :, :])
    return out
