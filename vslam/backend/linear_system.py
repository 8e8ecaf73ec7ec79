"""Sparse normal equations H d = -g of a pose graph: fixed sparsity pattern, vectorised assembly, sparse solve.

The pattern (which scalar entries of H are non-zero, and where each edge's 2k x 2k block lands) depends only on
the graph's edges and fixed nodes, so it is built once: every edge block entry gets a precomputed position in the
CSC data array and assembly is one `np.bincount` (duplicates summed), with no COO -> CSC conversion per iteration.
Fixed nodes are removed (the gauge). The variables are permuted by a fill-reducing ordering computed once on the
BLOCK graph (one vertex per free node) with SuperLU's minimum degree on A^T + A, expanded to the k scalars of each
node; each iteration then factorises with SuperLU in symmetric mode (no pivoting, the natural order of the already
permuted matrix). scikit-sparse's CHOLMOD would be faster but does not build from PyPI here (it needs cholmod.h);
measured alternatives on sphere2500 (15k unknowns): SuperLU's own COLAMD 0.63 s, scalar MMD_AT_PLUS_A 0.19 s,
block MMD_AT_PLUS_A + natural 0.10 s per factorisation (see scripts/bench_backend.py).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

_SUPERLU_SPD = dict(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))


def block_ordering(num_blocks: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fill-reducing order (num_blocks,) of the block graph with edges (a, b): order[new] = old block index."""
    if num_blocks == 0:
        return np.zeros(0, dtype=np.int64)
    keep = (a >= 0) & (b >= 0) & (a != b)
    a, b = a[keep], b[keep]
    # Values only make the matrix non-singular (diagonally dominant); the ordering depends on the pattern alone.
    A = sp.coo_matrix(
        (np.concatenate([np.ones(len(a) * 2), np.full(num_blocks, 4.0 * len(a) + 1.0)]),
         (np.concatenate([a, b, np.arange(num_blocks)]), np.concatenate([b, a, np.arange(num_blocks)]))),
        shape=(num_blocks, num_blocks),
    ).tocsc()
    lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", **_SUPERLU_SPD)
    # perm_c[old] = new column position.
    return np.argsort(lu.perm_c)


class NormalEquations:
    """Assembles and solves H d = -g for edge blocks; built once per graph structure (edges, fixed nodes)."""

    def __init__(self, num_nodes: int, k: int, i: np.ndarray, j: np.ndarray, fixed: np.ndarray) -> None:
        self.k = k
        free = ~np.asarray(fixed, dtype=bool)
        block_of_node = np.full(num_nodes, -1, dtype=np.int64)
        block_of_node[free] = np.arange(int(free.sum()))
        self.num_blocks = int(free.sum())
        self.free_nodes = np.flatnonzero(free)
        n = self.num_blocks * k
        self.n = n
        bi, bj = block_of_node[i], block_of_node[j]
        order = block_ordering(self.num_blocks, bi, bj)
        new_pos = np.empty(self.num_blocks, dtype=np.int64)
        new_pos[order] = np.arange(self.num_blocks)
        # Scalar index of each of the 2k rows of an edge block in the permuted system (-1 for fixed nodes).
        r = np.arange(k)
        pi = np.where(bi[:, None] >= 0, new_pos[np.maximum(bi, 0)][:, None] * k + r, -1)
        pj = np.where(bj[:, None] >= 0, new_pos[np.maximum(bj, 0)][:, None] * k + r, -1)
        idx = np.concatenate([pi, pj], axis=1)  # (E, 2k)
        E, m = idx.shape
        rows = np.broadcast_to(idx[:, :, None], (E, m, m)).ravel()
        cols = np.broadcast_to(idx[:, None, :], (E, m, m)).ravel()
        valid = (rows >= 0) & (cols >= 0)
        self._h_take = None if valid.all() else np.flatnonzero(valid)
        key = cols[valid] * n + rows[valid]
        # Diagonal entries always present, so LM damping and isolated nodes never hit a missing entry.
        diag_key = np.arange(n, dtype=np.int64) * (n + 1)
        uniq, inv = np.unique(np.concatenate([key, diag_key]), return_inverse=True)
        self._h_scatter = inv[: len(key)]
        self.nnz = len(uniq)
        self._indices = (uniq % n).astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(uniq // n, minlength=n))]).astype(np.int32)
        self._diag_pos = np.searchsorted(uniq, diag_key)
        gidx = idx.ravel()
        self._g_take = None if (gidx >= 0).all() else np.flatnonzero(gidx >= 0)
        self._g_scatter = gidx if self._g_take is None else gidx[self._g_take]
        # Scalar position in the permuted system of each free node's k tangent coordinates.
        self._node_pos = new_pos[:, None] * k + r  # (num_blocks, k), block order = free node order

    def assemble(self, H_blocks: np.ndarray, g_blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and g (n,) from edge blocks H_e (E, 2k, 2k) and g_e (E, 2k), duplicates summed."""
        h = H_blocks.ravel() if self._h_take is None else H_blocks.ravel()[self._h_take]
        g = g_blocks.ravel() if self._g_take is None else g_blocks.ravel()[self._g_take]
        data = np.bincount(self._h_scatter, weights=h, minlength=self.nnz)
        grad = np.bincount(self._g_scatter, weights=g, minlength=self.n)
        return data, grad

    def diagonal(self, data: np.ndarray) -> np.ndarray:
        """Diagonal (n,) of H given its CSC data."""
        return data[self._diag_pos]

    def solve(self, data: np.ndarray, grad: np.ndarray, damping: float = 0.0) -> np.ndarray:
        """Step d (num_nodes_free, k) solving (H + damping diag(H)) d = -g; raises np.linalg.LinAlgError if singular."""
        if self.n == 0:
            return np.zeros((0, self.k))
        if damping > 0.0:
            data = data.copy()
            diag = data[self._diag_pos]
            # Marquardt scaling, floored so that zero-curvature directions are damped too.
            data[self._diag_pos] = diag + damping * np.maximum(diag, 1e-9 * max(diag.max(), 1.0))
        H = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))
        try:
            lu = sla.splu(H, permc_spec="NATURAL", **_SUPERLU_SPD)
        except RuntimeError as exc:  # SuperLU reports an exactly singular factor this way
            raise np.linalg.LinAlgError(str(exc)) from exc
        x = lu.solve(-grad)
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError("non-finite step: the normal equations are singular (unconstrained node?)")
        return x[self._node_pos]
