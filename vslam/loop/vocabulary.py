"""Binary visual vocabulary: a k-majority vocabulary tree over ORB descriptors with TF-IDF weights (DBoW2 style).

After Gálvez-López & Tardós, "Bags of Binary Words for Fast Place Recognition in Image Sequences" (T-RO 2012):
descriptors are clustered hierarchically (branching k, depth L) with k-means++ seeding and k-majority updates
(the centroid of a binary cluster is the per-bit majority), the leaves are the words, a descriptor's word is found
by greedy descent, and each word carries an idf weight log(N_docs / n_docs_with_word) from the training images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from vslam.errors import VslamError
from vslam.geometry.int_sets import unique_ints, unique_ints_counts
from vslam.tracking.features import hamming
from vslam.loop.hamming import cluster_bit_counts, descend, nearest

_FILE_KEYS = ("centroids", "children", "word_of_node", "idf", "meta")


def _kmeanspp_seeds(desc: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of k initial centres chosen by k-means++ (probability proportional to squared Hamming distance)."""
    first = int(rng.integers(len(desc)))
    seeds = [first]
    dmin = hamming(desc, desc[first][None, :]).astype(np.float64)
    for _ in range(1, k):
        w = dmin * dmin
        total = w.sum()
        if total <= 0:  # every remaining descriptor equals a chosen centre
            break
        nxt = int(rng.choice(len(desc), p=w / total))
        seeds.append(nxt)
        dmin = np.minimum(dmin, hamming(desc, desc[nxt][None, :]))
    return np.asarray(seeds)


def k_majority(
    desc: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster binary descriptors (n, B) uint8 into at most k clusters: (centroids (c, B) uint8, labels (n,))."""
    centroids = desc[_kmeanspp_seeds(desc, k, rng)].copy()
    labels = np.full(len(desc), -1)
    for _ in range(iterations):
        new = nearest(desc, centroids)[0]
        if np.array_equal(new, labels):
            break
        labels = new
        ones = cluster_bit_counts(desc, labels, len(centroids))
        counts = np.bincount(labels, minlength=len(centroids))
        keep = counts > 0
        centroids = np.packbits((2 * ones[keep] > counts[keep, None]).astype(np.uint8), axis=1)
    labels = nearest(desc, centroids)[0]
    used = np.unique(labels)
    remap = np.full(len(centroids), -1)
    remap[used] = np.arange(len(used))
    return centroids[used], remap[labels]


@dataclass
class BinaryVocabulary:
    """Vocabulary tree: node centroids (n_nodes, B) uint8, children (n_nodes, k) (-1 = none), word id per node
    (-1 for inner nodes) and idf weight per word."""

    centroids: np.ndarray
    children: np.ndarray
    word_of_node: np.ndarray
    idf: np.ndarray
    branching: int
    depth: int

    @property
    def size(self) -> int:
        """Number of words (leaves)."""
        return len(self.idf)

    @classmethod
    def train(
        cls,
        descriptor_sets: Sequence[np.ndarray],
        branching: int = 10,
        depth: int = 3,
        seed: int = 0,
        iterations: int = 10,
        max_descriptors: int = 40000,
    ) -> "BinaryVocabulary":
        """Learn a tree from per-image descriptor sets (each (n_i, B) uint8); idf from the same images."""
        sets = [np.ascontiguousarray(d, dtype=np.uint8) for d in descriptor_sets if len(d)]
        if not sets:
            raise VslamError("vocabulary training got no descriptors: give keyframes with ORB descriptors")
        if branching < 2 or depth < 1:
            raise VslamError(f"vocabulary branching must be >= 2 and depth >= 1 (got {branching}, {depth})")
        rng = np.random.default_rng(seed)
        allx = np.concatenate(sets)
        if len(allx) > max_descriptors:  # cluster a seeded subsample; idf below still uses every image
            allx = allx[np.sort(rng.choice(len(allx), max_descriptors, replace=False))]

        centroids = [np.zeros(allx.shape[1], np.uint8)]
        children: list[list[int]] = [[]]
        stack = [(0, np.arange(len(allx)), 0)]
        while stack:
            node, members, level = stack.pop()
            if level == depth or len(members) <= 1:
                continue
            if len(members) <= branching:
                cents = np.unique(allx[members], axis=0)
                groups = [np.array([], int)] * len(cents)  # single-descriptor children are leaves
            else:
                cents, labels = k_majority(allx[members], branching, rng, iterations)
                groups = [members[labels == c] for c in range(len(cents))]
            for cent, grp in zip(cents, groups):
                child = len(centroids)
                centroids.append(cent)
                children.append([])
                children[node].append(child)
                stack.append((child, grp, level + 1))

        child_arr = np.full((len(centroids), branching), -1, np.int32)
        for n, ch in enumerate(children):
            child_arr[n, : len(ch)] = ch
        is_leaf = child_arr[:, 0] < 0
        is_leaf[0] = False if len(centroids) > 1 else True
        word_of_node = np.full(len(centroids), -1, np.int32)
        word_of_node[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
        voc = cls(np.asarray(centroids), child_arr, word_of_node, np.ones(int(is_leaf.sum())), branching, depth)
        voc.idf = voc._idf_from(sets)
        return voc

    def _idf_from(self, sets: Sequence[np.ndarray]) -> np.ndarray:
        """idf = log(N_images / images containing the word); a word no image hits gets the weight of one image."""
        docs_with_word = np.zeros(self.size)
        for d in sets:
            docs_with_word[unique_ints(self.words(d))] += 1.0
        return np.log(len(sets) / np.maximum(docs_with_word, 1.0))

    def assign(self, descriptors: np.ndarray, node_level: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(word id (N,), tree node at `node_level` (N,)) of descriptors (N, B) uint8 by greedy descent (Hamming).

        Level 0 is the root; a descriptor whose branch ends above node_level keeps its leaf as its node. The node
        ids group features for vocabulary-guided matching (DBoW2's direct index).
        """
        node, at_level = descend(descriptors, self.centroids, self.children, self.depth, node_level)
        return self.word_of_node[node], at_level

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id (N,) of each descriptor (N, B) uint8, by greedy descent of the tree (Hamming distance)."""
        return self.assign(descriptors)[0]

    def bow(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TF-IDF bag of words of one image: (sorted word ids (W,), weights (W,)) with weights summing to 1 (L1)."""
        return self.bow_from_words(self.words(descriptors))

    def bow_from_words(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TF-IDF bag of words (sorted word ids, L1-normalised weights) of an image given its features' words."""
        if len(words) == 0:
            return np.zeros(0, np.int32), np.zeros(0)
        ids, counts = unique_ints_counts(words)
        w = counts / counts.sum() * self.idf[ids]
        keep = w > 0  # a word present in every training image carries no information
        ids, w = ids[keep], w[keep]
        s = w.sum()
        return ids.astype(np.int32), (w / s if s > 0 else w)

    def save(self, path: str | Path) -> Path:
        """Write the vocabulary to an .npz file (loadable with BinaryVocabulary.load)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            centroids=self.centroids,
            children=self.children,
            word_of_node=self.word_of_node,
            idf=self.idf,
            meta=np.array([self.branching, self.depth]),
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> "BinaryVocabulary":
        """Read a vocabulary written by save(); raises VslamError naming the file when it is missing or not one."""
        path = Path(path)
        if not path.is_file():
            raise VslamError(f"{path}: vocabulary file not found (train one with BinaryVocabulary.train(...).save)")
        try:
            with np.load(path) as z:
                if any(k not in z for k in _FILE_KEYS):
                    raise KeyError(f"missing one of {_FILE_KEYS}")
                b, d = (int(x) for x in z["meta"])
                return cls(z["centroids"], z["children"], z["word_of_node"], z["idf"], b, d)
        except (OSError, ValueError, KeyError) as exc:
            raise VslamError(f"{path}: not a vslam vocabulary file ({exc}); write one with BinaryVocabulary.save")
