"""Hamming distances between packed binary descriptors (rows of 32 uint8 = 256 bits, as ORB) for place
recognition: the distance matrix, the nearest centre of every descriptor, the vocabulary tree's descent, the best
two matches within vocabulary groups and per-cluster bit counts, each one compiled pass over the descriptors as
four uint64 words (the 256-bit distance is the front-end's stereo_matching.hamming_words)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from vslam.tracking.features import hamming
from vslam.tracking.stereo_matching import hamming_words

NO_MATCH = np.int64(1 << 20)  # "no second candidate": larger than any 256-bit distance


def descriptor_words(desc: np.ndarray) -> np.ndarray:
    """Descriptors (N, 32) uint8 as (N, 4) uint64 words (a view when already contiguous uint8)."""
    d = np.ascontiguousarray(desc, dtype=np.uint8)
    if d.ndim != 2 or d.shape[1] != 32:
        raise ValueError(f"expected 32-byte descriptors (N, 32), got {d.shape}")
    return d.view(np.uint64)


def pairwise_hamming(a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Distance matrix (N, M) int32 between descriptors a (N, B) and b (M, B), in row chunks to bound memory."""
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    out = np.empty((len(a), len(b)), dtype=np.int32)
    step = max(1, chunk * 64 // max(1, len(b)))
    for s in range(0, len(a), step):
        out[s : s + step] = hamming(a[s : s + step, None, :], b[None, :, :])
    return out


@numba.njit(cache=True, nogil=True)
def _nearest_kernel(dw: np.ndarray, cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per descriptor word row of dw (N, 4): index of the nearest row of cw (K, 4) (the first on ties), distance."""
    n, k = dw.shape[0], cw.shape[0]
    label = np.zeros(n, np.int64)
    dist = np.zeros(n, np.int64)
    for i in range(n):
        best, arg = NO_MATCH, 0
        for c in range(k):
            d = hamming_words(dw[i], cw[c])
            if d < best:
                best, arg = d, c
        label[i], dist[i] = arg, best
    return label, dist


def nearest(desc: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index (N,) int64 of the nearest of centres (K, 32) for each descriptor (N, 32), first on ties; its
    distance (N,) int64 bits) = argmin / min of pairwise_hamming(desc, centres) along axis 1."""
    if len(centres) == 0:
        raise ValueError("nearest needs at least one centre")
    return _nearest_kernel(descriptor_words(desc), descriptor_words(centres))


@numba.njit(cache=True, nogil=True)
def _descend_kernel(dw: np.ndarray, cw: np.ndarray, children: np.ndarray, depth: int,
                    node_level: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy descent of the tree (children (n_nodes, k), -1 = none) from the root: (final node, node at
    node_level) per descriptor; children are compared in order and the first nearest wins."""
    n, k = dw.shape[0], children.shape[1]
    node = np.zeros(n, np.int64)
    at_level = np.zeros(n, np.int64)
    for i in range(n):
        cur = 0
        lev_node = 0
        for level in range(1, depth + 1):
            if children[cur, 0] >= 0:
                best, arg = NO_MATCH, children[cur, 0]
                for c in range(k):
                    ch = children[cur, c]
                    if ch < 0:
                        continue
                    d = hamming_words(dw[i], cw[ch])
                    if d < best:
                        best, arg = d, ch
                cur = arg
            if level == node_level:
                lev_node = cur
        node[i] = cur
        at_level[i] = cur if node_level >= depth else lev_node
    return node, at_level


def descend(desc: np.ndarray, centroids: np.ndarray, children: np.ndarray, depth: int,
            node_level: int) -> tuple[np.ndarray, np.ndarray]:
    """(leaf node (N,), node at node_level (N,)) of descriptors (N, 32) by greedy Hamming descent of a vocabulary
    tree with node centroids (n_nodes, 32) and children (n_nodes, k) (-1 = none); level 0 is the root."""
    return _descend_kernel(descriptor_words(desc), descriptor_words(centroids),
                           np.ascontiguousarray(children, np.int64), int(depth), int(node_level))


@numba.njit(cache=True, nogil=True)
def _group_best_two_kernel(order_t: np.ndarray, lo: np.ndarray, cnt: np.ndarray, qw: np.ndarray,
                           tw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query: over train features order_t[lo:lo+cnt] the nearest (first on ties, -1 if none), its distance and
    the second smallest distance (NO_MATCH when missing)."""
    n = qw.shape[0]
    best_t = np.full(n, -1, np.int64)
    d1 = np.full(n, NO_MATCH, np.int64)
    d2 = np.full(n, NO_MATCH, np.int64)
    for i in range(n):
        b, s, bt = NO_MATCH, NO_MATCH, -1
        for p in range(lo[i], lo[i] + cnt[i]):
            t = order_t[p]
            d = hamming_words(qw[i], tw[t])
            if d < b:
                s, b, bt = b, d, t
            elif d < s:
                s = d
        best_t[i], d1[i], d2[i] = bt, b, s
    return best_t, d1, d2


@dataclass(frozen=True)
class FeatureGroups:
    """Group labels (N,) of one keyframe's features (vocabulary nodes, labels in [0, n_labels)) with the features
    sorted by label (stable) and each label's first position and count in that order: built once per keyframe,
    so that every match against it finds a query's group by two lookups."""

    labels: np.ndarray
    order: np.ndarray
    start: np.ndarray
    count: np.ndarray

    @staticmethod
    def of(labels: np.ndarray, n_labels: int) -> "FeatureGroups":
        """The index of labels (N,) int in [0, n_labels)."""
        labels = np.asarray(labels, np.int64)
        count = np.bincount(labels, minlength=n_labels).astype(np.int64)
        return FeatureGroups(labels, np.argsort(labels, kind="stable").astype(np.int64), np.cumsum(count) - count,
                             count)


def group_best_two(desc_query: np.ndarray, groups_query: np.ndarray | FeatureGroups, desc_train: np.ndarray,
                   groups_train: np.ndarray | FeatureGroups) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each query descriptor (N, 32), among the train descriptors (M, 32) of its own group label: the nearest
    train index (-1 if the group has none; the lowest index on ties), its distance and the second smallest
    distance (bits; NO_MATCH when missing). Labels as arrays, or as FeatureGroups built once per keyframe."""
    gq = groups_query.labels if isinstance(groups_query, FeatureGroups) else np.asarray(groups_query, np.int64)
    if not isinstance(groups_train, FeatureGroups):
        labels = np.asarray(groups_train, np.int64)
        groups_train = FeatureGroups.of(labels, int(labels.max()) + 1 if len(labels) else 0)
    inside = (gq >= 0) & (gq < len(groups_train.count))  # other labels: no train feature, no candidate
    lo, cnt = np.zeros(len(gq), np.int64), np.zeros(len(gq), np.int64)
    lo[inside], cnt[inside] = groups_train.start[gq[inside]], groups_train.count[gq[inside]]
    return _group_best_two_kernel(groups_train.order, lo, cnt, descriptor_words(desc_query),
                                  descriptor_words(desc_train))


@numba.njit(cache=True, nogil=True)
def _bit_counts_kernel(desc: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """ones (k, 8 B): per cluster, how many member descriptors have each bit set (np.unpackbits bit order)."""
    n, nb = desc.shape
    ones = np.zeros((k, 8 * nb), np.int64)
    for i in range(n):
        row = ones[labels[i]]
        for j in range(nb):
            byte = desc[i, j]
            for b in range(8):
                row[8 * j + b] += (byte >> (7 - b)) & 1
    return ones


def cluster_bit_counts(desc: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """(k, 8 B) int64: for each of k clusters, the number of its descriptors (N, B) uint8 with each bit set, bits
    in np.unpackbits order (labels (N,) in [0, k))."""
    return _bit_counts_kernel(np.ascontiguousarray(desc, np.uint8), np.ascontiguousarray(labels, np.int64), int(k))
