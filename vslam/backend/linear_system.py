"""Sparse normal equations H d = -g of a pose graph: fixed sparsity pattern, vectorised assembly, sparse solve.

The pattern (which scalar entries of H are non-zero, and where each edge's blocks land) depends only on the graph's
edges and fixed nodes, so it is built once: every edge block entry gets a precomputed position in the CSC data
array and assembly is one `np.bincount` (duplicates summed), with no COO -> CSC conversion per iteration. Only the
lower triangle of the symmetric H is stored (78 instead of 144 entries per SE(3) edge: parking-garage's whole
optimisation 0.13-0.15 s instead of 0.16-0.18 s, mostly less memory traffic and fewer page faults).
Fixed nodes are removed (the gauge). The variables are permuted by a fill-reducing ordering computed once on the
BLOCK graph (one vertex per free node) with SuperLU's minimum degree on A^T + A, expanded to the k scalars of each
node. Measured on sphere2500 (15k unknowns, one SuperLU factorisation + solve, loaded 2-core machine): SuperLU's
own COLAMD 0.63 s, scalar MMD_AT_PLUS_A 0.19 s, block MMD_AT_PLUS_A + natural 0.10 s; this block ordering gives
1.34M non-zeros in L, less than GTSAM's COLAMD (1.49M) or METIS (1.50M) orderings of the same graph, or CHOLMOD's
AMD (1.55M) or METIS (1.63M), and fewer flops (2.7e8 vs 3.8e8 for CHOLMOD's AMD). Each iteration then factorises
the already permuted matrix in its natural order, with one of two solvers:
- CHOLMOD (scikit-sparse, preferred when `sksparse.cholmod` imports), which reads the lower triangle: the symbolic
  analysis (elimination tree, supernodes, and CHOLMOD's own choice of supernodal vs simplicial from the flop count)
  is done once on the pattern, then each iteration only refactorises numerically. Same H, loaded 2-core machine,
  OpenBLAS: sphere2500 40 ms vs SuperLU's 99 ms, parking-garage 10 vs 23 ms, M3500 4.5 vs 15 ms. With Debian's
  reference BLAS the supernodal factor is 3x slower (148 ms on sphere2500), so an optimised BLAS (libopenblas0)
  matters. scikit-sparse 0.5 needs SuiteSparse >= 7; 0.4.16 builds against Debian 12's libsuitesparse-dev (5.12).
- SuperLU (scipy, the fallback) in symmetric mode without pivoting on the mirrored full matrix, a full
  factorisation every iteration.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

try:
    from sksparse import cholmod
except ImportError:  # optional: `pip install vslam[fast]` with SuiteSparse's headers installed
    cholmod = None

LINEAR_SOLVERS = ("auto", "cholmod", "superlu")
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

    def __init__(
        self, num_nodes: int, k: int, i: np.ndarray, j: np.ndarray, fixed: np.ndarray, linear_solver: str = "auto"
    ) -> None:
        """Pattern of the graph with edges (i, j) (E,) over num_nodes nodes of tangent dimension k.

        linear_solver: 'cholmod', 'superlu' or 'auto' (CHOLMOD when scikit-sparse is installed, else SuperLU).
        """
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {linear_solver!r}")
        if linear_solver == "cholmod" and cholmod is None:
            raise ImportError("linear_solver='cholmod' needs scikit-sparse (pip install scikit-sparse)")
        self.linear_solver = "superlu" if linear_solver == "superlu" or cholmod is None else "cholmod"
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
        # Block pattern of the LOWER triangle (H is symmetric; CHOLMOD reads only the lower part): every diagonal
        # block, stored whole with its strict upper part left zero, plus one block per edge between free nodes.
        both = (pi >= 0) & (pj >= 0) & (pi != pj)
        lo, hi = np.minimum(pi, pj), np.maximum(pi, pj)
        keys = np.unique(np.concatenate([
            np.arange(M, dtype=np.int64) * (M + 1), lo[both] * M + hi[both],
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
        # Scatter of each edge's H_ii, H_jj lower triangles and H_ij into the CSC data (see `assemble`); H_ij lands
        # transposed when node i comes before j. Entries of fixed nodes, and of self-loop edges (whose blocks sum to
        # zero exactly: Ji = -Jj when X_i = X_j), go to one extra bin past the end (dropped).
        self._tril = np.tril_indices(k)
        pos_dropped = np.concatenate([pos_ab, np.full((1, k, k), self.nnz, dtype=pos_ab.dtype)])
        T = len(keys)
        t_ii = np.where((pi >= 0) & (pi != pj), diag_t[np.maximum(pi, 0)], T)
        t_jj = np.where((pj >= 0) & (pi != pj), diag_t[np.maximum(pj, 0)], T)
        t_ij = np.where(both, np.searchsorted(keys, np.where(both, lo * M + hi, 0)), T)
        pos_ij = pos_dropped[t_ij]
        pos_ij = np.where((pi > pj)[:, None, None], pos_ij, np.swapaxes(pos_ij, 1, 2))
        self._h_scatter = np.concatenate([
            pos_dropped[t_ii][:, self._tril[0], self._tril[1]],
            pos_dropped[t_jj][:, self._tril[0], self._tril[1]],
            pos_ij.reshape(len(pi), k * k),
        ], axis=1).ravel()  # (E, 2 k(k+1)/2 + k^2)
        gidx = np.where(ends[:, :, None] >= 0, ends[:, :, None] * k + r, self.n).ravel()  # (E, p, a)
        self._g_scatter = gidx
        # Scalar position in the permuted system of each free node's k tangent coordinates.
        self._node_pos = new_pos[:, None] * k + r  # (num_blocks, k), block order = free node order
        self._factor = None
        if self.linear_solver == "cholmod" and self.n > 0:
            # Symbolic analysis of the pattern alone, reused by every numeric factorisation.
            self._factor = cholmod.analyze(self._lower(np.ones(self.nnz)), mode="auto", ordering_method="natural")

    def _lower(self, data: np.ndarray) -> sp.csc_matrix:
        """Lower triangle of H (n, n) as CSC, plus zeros above the diagonal inside diagonal blocks."""
        H = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))
        H.has_sorted_indices = True  # by construction; spares CHOLMOD's wrapper an O(nnz) check per call
        return H

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """The full symmetric H (n, n) as CSC from its CSC data (nnz,)."""
        L = self._lower(data)
        return (L + sp.tril(L, k=-1, format="csc").T).tocsc()

    def assemble(
        self, H_ii: np.ndarray, H_jj: np.ndarray, H_ij: np.ndarray, g_blocks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and g (n,) from each edge's blocks H_ii, H_jj, H_ij (E, k, k) and g_e (E, 2, k).

        Only the lower triangle is stored, so each edge contributes 2 k(k+1)/2 + k^2 entries (78 for SE(3)) instead
        of (2k)^2 = 144: half the scatter, and much less memory traffic per iteration.
        """
        E, k = len(H_ii), self.k
        rows, cols = self._tril
        m = len(rows)
        W = np.empty((E, 2 * m + k * k))
        W[:, :m] = H_ii[:, rows, cols]
        W[:, m: 2 * m] = H_jj[:, rows, cols]
        W[:, 2 * m:] = H_ij.reshape(E, k * k)
        data = np.bincount(self._h_scatter, weights=W.ravel(), minlength=self.nnz + 1)[: self.nnz]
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
        if self._factor is not None:
            try:
                self._factor.cholesky_inplace(self._lower(data))
            except cholmod.CholmodError as exc:  # not positive definite
                raise np.linalg.LinAlgError(str(exc)) from exc
            x = self._factor.solve_A(-grad)
        else:
            try:
                lu = sla.splu(self.matrix(data), permc_spec="NATURAL", **_SUPERLU_SPD)
            except RuntimeError as exc:  # SuperLU reports an exactly singular factor this way
                raise np.linalg.LinAlgError(str(exc)) from exc
            x = lu.solve(-grad)
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError("non-finite step: the normal equations are singular (unconstrained node?)")
        return x[self._node_pos]
