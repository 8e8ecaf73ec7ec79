"""Keyframe database of TF-IDF bag-of-words vectors scored with DBoW2's L1 similarity, vectorised over entries.

Two layouts, by vocabulary size. A small vocabulary (at most DENSE_MAX_WORDS words, as the one learnt at the start
of a run: 10^3 words) is hit by most of its words in every keyframe, so the rows are kept as one word-major dense
table (n_words, keyframes) float32: a query reads only its own words' rows of it, contiguously, in one compiled
pass (at 4500 keyframes 0.8 ms against 34 ms for the entry list; scripts/bench_map_growth.py). A large vocabulary
keeps the entry list (word id, weight, row) per stored word, as a dense table would hold mostly zeros. Both give
the same scores, bit for bit."""

from __future__ import annotations

import numba
import numpy as np

DENSE_MAX_WORDS = 4096  # vocabularies up to this many words use the dense table (16 KB per keyframe at most)


@numba.njit(cache=True, nogil=True)
def _dense_scores_kernel(table: np.ndarray, q_words: np.ndarray, q_weights: np.ndarray, rows: int) -> np.ndarray:
    """sum_w min(q_w, d_rw) (rows,) float64 over the query's words (ascending) of a word-major table (n_words, cap)
    float32: in each row the same additions, in the same order, as a bincount over its sorted entries."""
    out = np.zeros(rows)
    for i in range(q_words.shape[0]):
        col = table[q_words[i]]
        qw = q_weights[i]
        for r in range(rows):
            d = col[r]
            out[r] += d if d < qw else qw
    return out


class BowDatabase:
    """Append-only store of L1-normalised BoW vectors (one row per keyframe, in insertion order).

    Scores are s(q, d) = 1 - 0.5 |q - d|_1, which for non-negative L1-normalised vectors equals
    sum_w min(q_w, d_w): only the words both vectors contain contribute, so a query touches each stored
    entry once (no per-keyframe Python loop).
    """

    def __init__(self, n_words: int, dense: bool | None = None) -> None:
        self.n_words = n_words
        self.dense = n_words <= DENSE_MAX_WORDS if dense is None else bool(dense)
        self._row_end: list[int] = []  # entries of row r are [row_end[r-1], row_end[r])
        self._nnz = 0
        if self.dense:
            self._table = np.zeros((n_words, 64), np.float32)  # column r = row r's weights, word-major
        else:
            self._words = np.zeros(1024, np.int32)
            self._weights = np.zeros(1024, np.float32)
            self._rows = np.zeros(1024, np.int32)

    def __len__(self) -> int:
        return len(self._row_end)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored vectors' arrays (the capacity grown so far)."""
        arrays = [self._table] if self.dense else [self._words, self._weights, self._rows]
        return sum(a.nbytes for a in arrays)

    def add(self, word_ids: np.ndarray, weights: np.ndarray) -> int:
        """Append one BoW vector (word ids (W,), L1-normalised weights (W,)); returns its row index."""
        n, row = len(word_ids), len(self._row_end)
        if self.dense:
            if row == self._table.shape[1]:
                grown = np.zeros((self.n_words, 2 * row), np.float32)
                grown[:, :row] = self._table
                self._table = grown
            self._table[np.asarray(word_ids, np.int64), row] = weights
        else:
            if self._nnz + n > len(self._words):
                cap = max(2 * len(self._words), self._nnz + n)
                self._words = np.resize(self._words, cap)
                self._weights = np.resize(self._weights, cap)
                self._rows = np.resize(self._rows, cap)
            sl = slice(self._nnz, self._nnz + n)
            self._words[sl] = word_ids
            self._weights[sl] = weights
            self._rows[sl] = row
        self._nnz += n
        self._row_end.append(self._nnz)
        return row

    def scores(self, word_ids: np.ndarray, weights: np.ndarray, rows: int | None = None) -> np.ndarray:
        """L1 scores in [0, 1] of a query vector against stored rows [0, rows) (all rows by default)."""
        rows = len(self) if rows is None else max(0, min(rows, len(self)))
        if rows == 0:
            return np.zeros(0)
        q = np.zeros(self.n_words, np.float32)
        q[word_ids] = weights
        if self.dense:
            words = np.flatnonzero(q > 0)  # ascending and unique, as a stored row's entries
            return _dense_scores_kernel(self._table, words, q[words], rows)
        end = self._row_end[rows - 1]
        contrib = np.minimum(self._weights[:end], q[self._words[:end]])
        return np.bincount(self._rows[:end], weights=contrib, minlength=rows).astype(np.float64)
