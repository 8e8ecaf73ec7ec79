"""Keyframe database of TF-IDF bag-of-words vectors scored with DBoW2's L1 similarity, vectorised over entries."""

from __future__ import annotations

import numpy as np


class BowDatabase:
    """Append-only store of L1-normalised BoW vectors (one row per keyframe, in insertion order).

    Scores are s(q, d) = 1 - 0.5 |q - d|_1, which for non-negative L1-normalised vectors equals
    sum_w min(q_w, d_w): only the words both vectors contain contribute, so a query touches each stored
    entry once (no per-keyframe Python loop).
    """

    def __init__(self, n_words: int) -> None:
        self.n_words = n_words
        self._words = np.zeros(1024, np.int32)
        self._weights = np.zeros(1024, np.float32)
        self._rows = np.zeros(1024, np.int32)
        self._nnz = 0
        self._row_end: list[int] = []  # entries of row r are [row_end[r-1], row_end[r])

    def __len__(self) -> int:
        return len(self._row_end)

    def add(self, word_ids: np.ndarray, weights: np.ndarray) -> int:
        """Append one BoW vector (word ids (W,), L1-normalised weights (W,)); returns its row index."""
        n = len(word_ids)
        if self._nnz + n > len(self._words):
            cap = max(2 * len(self._words), self._nnz + n)
            self._words = np.resize(self._words, cap)
            self._weights = np.resize(self._weights, cap)
            self._rows = np.resize(self._rows, cap)
        sl = slice(self._nnz, self._nnz + n)
        self._words[sl] = word_ids
        self._weights[sl] = weights
        self._rows[sl] = len(self._row_end)
        self._nnz += n
        self._row_end.append(self._nnz)
        return len(self._row_end) - 1

    def scores(self, word_ids: np.ndarray, weights: np.ndarray, rows: int | None = None) -> np.ndarray:
        """L1 scores in [0, 1] of a query vector against stored rows [0, rows) (all rows by default)."""
        rows = len(self) if rows is None else max(0, min(rows, len(self)))
        if rows == 0:
            return np.zeros(0)
        end = self._row_end[rows - 1]
        q = np.zeros(self.n_words, np.float32)
        q[word_ids] = weights
        contrib = np.minimum(self._weights[:end], q[self._words[:end]])
        return np.bincount(self._rows[:end], weights=contrib, minlength=rows).astype(np.float64)
