"""Sparse normal equations H d = -g of a pose graph: fixed sparsity pattern, vectorised assembly, sparse solve.

The pattern (which scalar entries of H are non-zero, and where each edge's 2k x 2k block lands) depends only on
the graph's edges and fixed nodes, so it is built once: every edge block entry gets a precomputed position in the
CSC data array and assembly is one `np.bincount` (duplicates summed), with no COO -> CSC conversion per iteration.
Fixed nodes are removed (the gauge). The variables are permuted by a fill-reducing ordering computed once on the
BLOCK graph (one vertex per free node) with SuperLU's minimum degree on A^T + A, expanded to the k scalars of each
node; each iteration then factorises with SuperLU in symmetric mode (no pivoting, the natural order of the already
permuted matrix). Measured on sphere2500 (15k unknowns, one factorisation + solve, loaded 2-core machine):
SuperLU's own COLAMD 0.63 s, scalar MMD_AT_PLUS_A 0.19 s, block MMD_AT_PLUS_A + natural 0.10 s; this block ordering
gives 1.34M non-zeros in L, less than GTSAM's own COLAMD (1.49M) or METIS (1.50M) orderings of the same graph.
CHOLMOD through scikit-sparse does not build from PyPI here (it needs cholmod.h); the self-contained `cholespy`
wheel (CHOLMOD with reference BLAS, re-analysing every call) measured slower than SuperLU (0.20 s vs 0.19 s on
sphere2500, 61 vs 33 ms on parking-garage), so it is not used.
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
        self.n = self.num_blocks * k
        bi, bj = block_of_node[i], block_of_node[j]
        order = block_ordering(self.num_blocks, bi, bj)
        new_pos = np.empty(self.num_blocks, dtype=np.int64)
        new_pos[order] = np.arange(self.num_blocks)
        M = self.num_blocks
        # Edge ends in the permuted block order (-1 for fixed nodes).
        pi = np.where(bi >= 0, new_pos[np.maximum(bi, 0)], -1)
        pj = np.where(bj >= 0, new_pos[np.maximum(bj, 0)], -1)
        ends = np.stack([pi, pj], axis=1)  # (E, 2)
        # Block pattern: every diagonal block plus both off-diagonal blocks of each edge between free nodes.
        both = (pi >= 0) & (pj >= 0) & (pi != pj)
        keys = np.unique(np.concatenate([
            np.arange(M, dtype=np.int64) * (M + 1),
            pj[both] * M + pi[both], pi[both] * M + pj[both],
        ]))  # key = block_col * M + block_row, sorted = block CSC order
        bcol, brow = keys // M, keys % M
        bptr = np.concatenate([[0], np.cumsum(np.bincount(bcol, minlength=M))])
        count = np.diff(bptr)  # blocks per block column
        rank = np.arange(len(keys)) - bptr[bcol]
        # Scalar CSC: column J*k+b holds count[J]*k rows; block t at (brow, bcol) puts entry (a, b) at
        # k^2 bptr[J] + b count[J] k + rank k + a.
        base = k * k * bptr[bcol] + rank * k  # (T,)
        stride = count[bcol] * k  # (T,)
        r = np.arange(k)
        self.nnz = int(k * k * len(keys))
        self._indptr = (k * k * bptr[:-1, None] + r[None, :] * (count * k)[:, None]).ravel()
        self._indptr = np.append(self._indptr, self.nnz).astype(np.int32)
        pos_ab = base[:, None, None] + r[:, None] + r[None, :] * stride[:, None, None]  # (T, a, b)
        indices = np.empty(self.nnz, dtype=np.int32)
        indices[pos_ab.ravel()] = np.broadcast_to((brow[:, None] * k + r)[:, :, None], pos_ab.shape).ravel()
        self._indices = indices
        diag_t = np.searchsorted(keys, np.arange(M, dtype=np.int64) * (M + 1))
        self._diag_pos = pos_ab[diag_t][:, r, r].ravel()  # block order, which is the scalar order
        # Scatter of each edge's (2k x 2k) block, laid out (E, p, a, q, b), into the CSC data.
        E = len(i)
        P = ends[:, :, None]
        Q = ends[:, None, :]
        valid = (P >= 0) & (Q >= 0)  # (E, 2, 2)
        t = np.searchsorted(keys, np.where(valid, Q * M + P, 0))
        scatter = (base[t][:, :, None, :, None] + r[None, None, :, None, None]
                   + r[None, None, None, None, :] * stride[t][:, :, None, :, None])  # (E, p, a, q, b)
        # Entries of fixed nodes go to one extra bin past the end (dropped), which is cheaper than a gather.
        valid_full = np.broadcast_to(valid[:, :, None, :, None], scatter.shape)
        self._h_scatter = np.where(valid_full, scatter, self.nnz).ravel()
        gidx = np.where(ends[:, :, None] >= 0, ends[:, :, None] * k + r, self.n).ravel()  # (E, p, a)
        self._g_scatter = gidx
        # Scalar position in the permuted system of each free node's k tangent coordinates.
        self._node_pos = new_pos[:, None] * k + r  # (num_blocks, k), block order = free node order

    def assemble(self, H_blocks: np.ndarray, g_blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and g (n,) from edge blocks H_e (E, 2k, 2k) and g_e (E, 2k), duplicates summed."""
        data = np.bincount(self._h_scatter, weights=H_blocks.ravel(), minlength=self.nnz + 1)[: self.nnz]
        grad = np.bincount(self._g_scatter, weights=g_blocks.ravel(), minlength=self.n + 1)[: self.n]
        return data, grad

    def diagonal(self, data: np.ndarray) -> np.ndarray:
        """Diagonal (n,) of H given its CSC data."""
        return data[self._diag_pos]

    def solve(self, data: np.ndarray, grad: np.ndarray, damping: float = 0.0) -> np.ndarray:
        """Step d (free nodes, k) solving (H + damping diag(H)) d = -g; raises np.linalg.LinAlgError if singular."""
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
