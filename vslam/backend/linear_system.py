"""Sparse normal equations H d = -g of a pose graph: fixed sparsity pattern, vectorised assembly, sparse solve.

The pattern (which scalar entries of H are non-zero, and where each edge's blocks land) depends only on the graph's
edges and fixed nodes, so it is built once (`NormalEquations`). Only the lower triangle of the symmetric H is
stored, in CSC; every column of a k x k block is a contiguous run of k entries starting at a multiple of k, so the
CSC data viewed as rows of k holds one row per block column, and the gradient one row per node. Each edge's blocks
come as such rows, edges oriented so that their off-diagonal block is stored as computed, in `edge_order`: a
compiled pass (`EdgeBlocks.add_rows` through `assemble_rows`) adds each edge's rows straight into one buffer kept for
the optimisation, at the rows `_target` precomputes (no COO -> CSC conversion, no per-scalar scatter). The numpy
reference (`EdgeBlocks.blocks`, a chunk of edges at a time, through `assemble_edge_blocks`) adds each chunk by a
product of a sparse matrix with one non-zero per column (which row goes where) with those rows.
Fixed nodes are removed (the gauge). The variables are permuted by a fill-reducing ordering computed once on the
BLOCK graph (one vertex per free node), expanded to the k scalars of each node:
- with CHOLMOD, its AMD on the block graph (~1 ms, `block_ordering_for_cholmod`);
- with SuperLU, the minimum degree only. Measured on sphere2500 (15k unknowns, one SuperLU factorisation + solve,
  loaded 2-core machine): SuperLU's own COLAMD 0.63 s, scalar MMD_AT_PLUS_A 0.19 s, block MMD_AT_PLUS_A + natural
  0.10 s; the block minimum degree gives 1.34M non-zeros in L, less than GTSAM's COLAMD (1.49M) or METIS (1.50M)
  orderings of the same graph, or CHOLMOD's AMD (1.55M) or METIS (1.63M), and fewer flops (2.7e8 vs 4.0e8 for AMD).
Each iteration then factorises the already permuted matrix in its natural order, with one of two solvers:
- CHOLMOD (scikit-sparse, preferred when `sksparse.cholmod` imports), which reads the lower triangle: the symbolic
  analysis (elimination tree, supernodes, and CHOLMOD's own choice of supernodal vs simplicial from the flop count,
  which measured right on all five benchmark graphs) is done once on the pattern, then each iteration only
  refactorises numerically. Same H, loaded 2-core machine, OpenBLAS: sphere2500 40 ms vs SuperLU's 99 ms,
  parking-garage 10 vs 23 ms, M3500 4.5 vs 15 ms. With Debian's reference BLAS the supernodal factor is 3x slower
  (148 ms on sphere2500), so an optimised BLAS (libopenblas0) matters. CHOLMOD's own OpenMP loops are run on the
  calling thread (`_serial_openmp`): parking-garage 6-7.5 ms per factorisation instead of 9-22 ms, sphere2500 26
  instead of 40-107 ms (the range: how busy the other core is). scikit-sparse 0.5 needs SuiteSparse >= 7;
  0.4.16 builds against Debian 12's libsuitesparse-dev (5.12).
- SuperLU (scipy, the fallback) in symmetric mode without pivoting on the mirrored full matrix, a full
  factorisation every iteration.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

try:  # scipy's own sparse x dense kernel, called directly to add into a kept buffer
    from scipy.sparse._sparsetools import csc_matvecs as _csc_matvecs
except ImportError:  # pragma: no cover - private module: fall back to the public product
    _csc_matvecs = None

try:
    from sksparse import cholmod
except ImportError:  # optional: `pip install vslam[fast]` with SuiteSparse's headers installed
    cholmod = None

LINEAR_SOLVERS = ("auto", "cholmod", "superlu")


def _loaded_libgomp() -> ctypes.CDLL | None:
    """GNU OpenMP runtime if this process has already loaded it (CHOLMOD links it), else None (never loads it)."""
    try:
        return ctypes.CDLL("libgomp.so.1", mode=os.RTLD_NOLOAD)
    except (OSError, AttributeError):  # not loaded, not Linux/glibc
        return None


_GOMP = _loaded_libgomp() if cholmod is not None else None


@contextmanager
def _serial_openmp() -> Iterator[None]:
    """Run the enclosed CHOLMOD calls with every OpenMP parallel region inactive (one thread), then restore.

    SuiteSparse 5's CHOLMOD opens tiny `omp parallel for num_threads(4)` loops per supernode (zeroing it, clearing
    maps), a thread count compiled in, so OMP_NUM_THREADS does not change it. On a 2-core machine each region
    wakes three sleeping threads through futexes: ~1000 context switches per parking-garage factorisation, which
    then takes 11-22 ms instead of 7.5 ms (measured in one process, same factor, same matrix; the 22 ms when the
    other core is busy). max-active-levels 0 makes every region run on the calling thread; it is a process-wide
    setting, so it is only held for the duration of the calls."""
    if _GOMP is None:
        yield
        return
    levels = _GOMP.omp_get_max_active_levels()
    _GOMP.omp_set_max_active_levels(0)
    try:
        yield
    finally:
        _GOMP.omp_set_max_active_levels(levels)


_SUPERLU_SPD = dict(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))


def block_ordering(num_blocks: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fill-reducing order (num_blocks,) of the block graph with edges (a, b): order[new] = old block index.

    SuperLU's minimum degree on A^T + A (the ordering of the SuperLU solver path)."""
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
    return np.argsort(lu.perm_c)  # perm_c[old] = new column position


def block_ordering_for_cholmod(num_blocks: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fill-reducing order (num_blocks,) of the block graph with edges (a, b) for CHOLMOD: its AMD (with the
    elimination-tree postorder), ~1 ms.

    AMD factorises as fast as SuperLU's minimum degree or faster everywhere, although its factor can need more
    flops (same H, interleaved, loaded 2-core machine: parking-garage 8.5 vs 10.0 ms, M3500 4.1 vs 4.4 ms;
    sphere2500, 4.05e8 vs 2.75e8 flops, CPU time 35-38 vs 36-40 ms, best and median of 25): the supernodal factor
    is not bound by its flops. Minimum degree (4-8 ms more set-up) is therefore not computed for CHOLMOD."""
    if num_blocks == 0:
        return np.zeros(0, dtype=np.int64)
    keep = (a >= 0) & (b >= 0) & (a != b)
    lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
    diag = np.arange(num_blocks)
    L = sp.csc_matrix(  # lower triangle; values are not read by the analysis
        (np.ones(len(lo) + num_blocks), (np.concatenate([hi, diag]), np.concatenate([lo, diag]))),
        shape=(num_blocks, num_blocks),
    )
    with _serial_openmp():
        return cholmod.analyze(L, mode="simplicial", ordering_method="amd").P()


@numba.njit(cache=True, nogil=True)
def _write_block_row_indices(seg: np.ndarray, first_row: np.ndarray, indices: np.ndarray) -> None:
    """indices[seg[t, b], a] = first_row[t] + a: the k scalar row indices of block t in each of its k columns'
    segments (`NormalEquations`; parking-garage 1.6 ms as a numpy scatter of (T, k, k) values)."""
    k = indices.shape[1]
    for t in range(seg.shape[0]):
        base = first_row[t]
        for b in range(k):
            row = seg[t, b]
            for a in range(k):
                indices[row, a] = base + a


def _same_memory(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two 1-D arrays are views of exactly the same memory (start, length, stride)."""
    return (a.__array_interface__["data"][0] == b.__array_interface__["data"][0] and a.shape == b.shape
            and a.strides == b.strides)


def resolve_linear_solver(linear_solver: str) -> str:
    """'cholmod' or 'superlu' for a requested 'auto', 'cholmod' or 'superlu'; raises if unknown or unavailable."""
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {linear_solver!r}")
    if linear_solver == "cholmod" and cholmod is None:
        raise ImportError("linear_solver='cholmod' needs scikit-sparse (pip install scikit-sparse)")
    return "superlu" if linear_solver == "superlu" or cholmod is None else "cholmod"


class NormalEquations:
    """Assembles and solves H d = -g for edge blocks; built once per graph structure (edges, fixed nodes)."""

    def __init__(
        self, num_nodes: int, k: int, i: np.ndarray, j: np.ndarray, fixed: np.ndarray, linear_solver: str = "auto"
    ) -> None:
        """Pattern of the graph with edges (i, j) (E,) over num_nodes nodes of tangent dimension k.

        linear_solver: 'cholmod', 'superlu' or 'auto' (CHOLMOD when scikit-sparse is installed, else SuperLU).
        """
        self.linear_solver = resolve_linear_solver(linear_solver)
        self.k = k
        free = ~np.asarray(fixed, dtype=bool)
        block_of_node = np.full(num_nodes, -1, dtype=np.int64)
        block_of_node[free] = np.arange(int(free.sum()))
        self.num_blocks = int(free.sum())
        self.free_nodes = np.flatnonzero(free)
        self.n = self.num_blocks * k
        bi, bj = block_of_node[i], block_of_node[j]
        if self.linear_solver == "cholmod":
            order = block_ordering_for_cholmod(self.num_blocks, bi, bj)
        else:
            order = block_ordering(self.num_blocks, bi, bj)
        new_pos = np.empty(self.num_blocks, dtype=np.int64)
        new_pos[order] = np.arange(self.num_blocks)
        M = self.num_blocks
        # Edge ends in the permuted block order (-1 for fixed nodes).
        position = np.append(new_pos, -1)  # block -1 (a fixed node) stays -1; also works with no free node
        pi, pj = position[bi], position[bj]
        # Edges are used oriented from the later to the earlier node (pi > pj, see `assemble_edge_blocks`): the
        # `flipped` ones reversed, as the same cost term (`EdgeBlocks.orient`).
        self.flipped = pi < pj
        pi, pj = np.where(self.flipped, pj, pi), np.where(self.flipped, pi, pj)
        # Assembly order of the edges: those used as given first, then the reversed ones (stable), so that every
        # chunk of `EdgeBlocks.blocks` is all one or the other (no per-edge swap of Jacobians).
        self.edge_order = np.argsort(self.flipped, kind="stable")
        # Block pattern of the LOWER triangle (H is symmetric; CHOLMOD reads only the lower part): every diagonal
        # block, stored whole, plus one block per edge between free nodes, at block row pi, block column pj.
        # key = block_col * M + block_row, sorted = block CSC order; one stable sort gives both the distinct blocks
        # and each edge's block (no np.unique + searchsorted: 0.25 vs 1 ms on parking-garage, line profiler).
        both = (pi >= 0) & (pj >= 0) & (pi != pj)
        all_keys = np.concatenate([np.arange(M, dtype=np.int64) * (M + 1), np.where(both, pj * M + pi, -1)])
        sort = np.argsort(all_keys, kind="stable")
        sorted_keys = all_keys[sort]
        first = np.empty(len(sorted_keys), dtype=bool)
        first[:1] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
        first &= sorted_keys >= 0  # key -1: edges without an off-diagonal block
        block_of_sorted = np.cumsum(first) - 1
        keys = sorted_keys[first]
        block_of_key = np.empty(len(all_keys), dtype=np.int64)
        block_of_key[sort] = block_of_sorted
        bcol, brow = np.divmod(keys, M)
        T = len(keys)
        bptr = np.zeros(M + 1, dtype=np.int64)
        np.cumsum(np.bincount(bcol, minlength=M), out=bptr[1:])
        count = np.diff(bptr)  # blocks per block column
        rank = np.arange(T) - bptr[bcol]
        # Scalar CSC: column J*k+b holds count[J]*k rows, the rows brow*k + a of block column J's blocks (the same
        # list for each of its k columns). Block t at (brow, bcol) puts entry (a, b) at
        # k^2 bptr[J] + b count[J] k + rank k + a: column b of block t is the k contiguous entries from
        # k (k bptr[J] + rank + b count[J]), a multiple of k. Viewed as rows of k, the CSC data is one row per block
        # column, and so is the gradient (rows nnz/k + block). Each edge contributes 3k + 2 such rows
        # (`EdgeBlocks.blocks`): the rows of H_ji (= the columns of H_ij, stored as is at block (pi, pj))
        # interleaved with those of H_jj (= its columns, symmetric), g_i, g_j, then the rows of H_ii. Rows of fixed
        # nodes and of self-loop edges (whose blocks sum to zero exactly: Ji = -Jj when X_i = X_j) go to one dropped
        # row. Diagonal blocks are added whole: CHOLMOD reads only the lower triangle of its (lower-stored) input,
        # so their upper halves are never read.
        r = np.arange(k)
        self.nnz = int(k * k * T)
        seg_rows = self.nnz // k
        drop = seg_rows + M
        self._rows = drop + 1
        # Segment row of column b of every block (T + 1, k), the last row a sentinel block in the dropped row.
        seg = np.empty((T + 1, k), dtype=np.int64)
        np.add((k * bptr[bcol] + rank)[:, None], r * count[bcol][:, None], out=seg[:T])
        seg[T] = drop
        # The row indices, written per segment (k entries) instead of gathered per entry from nnz-sized index
        # arrays: 0.7 vs 2.7 ms (line profiler) and ~900 fewer page faults on parking-garage.
        indices = np.empty((seg_rows, k), dtype=np.int32)
        _write_block_row_indices(seg[:T], brow * k, indices)
        self._indices = indices.reshape(-1)
        self._indptr = np.zeros(self.n + 1, dtype=np.int32)
        np.cumsum(np.repeat(count * k, k), out=self._indptr[1:])
        diag_t = bptr[:-1]  # lower triangle: the diagonal block is the first (smallest row) of its column
        self._diag_pos = (seg[diag_t] * k + r).ravel()  # block = scalar order
        diag_or_sentinel = np.append(diag_t, T)  # indexed by -1 (fixed node): the sentinel block
        t_ii = np.where(pi != pj, diag_or_sentinel[pi], T)
        t_jj = np.where(pi != pj, diag_or_sentinel[pj], T)
        t_ij = np.where(both, block_of_key[M:], T)
        E = len(pi)
        target = np.empty((E, 3 * k + 2), dtype=np.int32)
        target[:, 0: 2 * k: 2] = seg[t_ij]
        target[:, 1: 2 * k: 2] = seg[t_jj]
        target[:, 2 * k] = np.where(pi >= 0, seg_rows + pi, drop)
        target[:, 2 * k + 1] = np.where(pj >= 0, seg_rows + pj, drop)
        target[:, 2 * k + 2:] = seg[t_ii]
        # Assembly (`assemble_edge_blocks`): row n of the edge rows goes to row target[n], i.e. a sparse matrix with
        # one unit non-zero per column times the rows, applied chunk by chunk.
        self._target = target[self.edge_order].reshape(-1)  # rows in assembly order (`edge_order`)
        self._out: np.ndarray | None = None  # (rows, k) assembly output, allocated on the first assembly
        self._unit_ptr: np.ndarray | None = None  # column pointers and values of one chunk's unit matrix
        self._units: np.ndarray | None = None
        # Scalar position in the permuted system of each free node's k tangent coordinates.
        self._node_pos = new_pos[:, None] * k + r  # (num_blocks, k), block order = free node order
        self._factor = None
        self._assembled_lower: sp.csc_matrix | None = None
        if self.linear_solver == "cholmod" and self.n > 0:
            # Symbolic analysis of the pattern alone, reused by every numeric factorisation.
            # The values are not read: the (still unused) assembly buffer serves, rather than nnz fresh ones.
            self._out = np.zeros((self._rows, k))
            pattern = self._lower(self._out[: self.nnz // k].reshape(-1))
            # The assembly always writes H into this buffer: the same matrix object then serves every undamped
            # factorisation (scipy's constructor checks cost ~0.1 ms per call, smallGrid3D's factor 1 ms).
            self._assembled_lower = pattern
            with _serial_openmp():
                self._factor = cholmod.analyze(pattern, mode="auto", ordering_method="natural")

    def _lower(self, data: np.ndarray) -> sp.csc_matrix:
        """Lower triangle of H (n, n) as CSC, plus the (unread) upper halves of the diagonal blocks."""
        H = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))
        H.has_sorted_indices = True  # by construction; spares CHOLMOD's wrapper an O(nnz) check per call
        return H

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """The full symmetric H (n, n) as CSC from its CSC data (nnz,)."""
        L = sp.tril(self._lower(data), format="csc")  # the diagonal blocks' upper halves are not maintained
        return (L + sp.tril(L, k=-1, format="csc").T).tocsc()

    def assemble_edge_blocks(self, chunks: Iterable[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and g (n,) from chunks (first edge in `edge_order`, rows (C, 3k + 2, k)) of each
        (oriented, see `flipped`) edge's k-rows: the rows of H_ji and H_jj interleaved, g_i^T, g_j^T, the rows of H_ii
        (`EdgeBlocks.blocks`). Both are views of one buffer, overwritten by the next assembly.

        Every row is a contiguous k-run of the CSC data (or of g), so assembly is a sparse (one unit non-zero per
        column) times dense (rows of k) product, scipy's csc_matvecs (parking-garage 0.75 ms against 1.3 ms for
        `np.bincount` one scalar at a time), here added chunk by chunk into a buffer kept for the optimisation:
        the edge rows then only ever exist for one chunk (1 MB, in cache, instead of 6 MB for all edges) and the
        2.3 MB output is paged in once, not per linearisation (parking-garage, interleaved with GTSAM as in the
        benchmark: ~1300 fewer page faults per optimisation, the first two linearisations 2.8 ms faster).
        """
        k, width = self.k, 3 * self.k + 2
        if self._out is None:
            self._out = np.zeros((self._rows, k))
        else:
            self._out.fill(0.0)
        out = self._out
        for first_edge, rows in chunks:
            cols = len(rows) * width
            target = self._target[first_edge * width: first_edge * width + cols]
            if _csc_matvecs is not None:
                if self._unit_ptr is None or len(self._unit_ptr) < cols + 1:
                    self._unit_ptr = np.arange(cols + 1, dtype=np.int32)
                    self._units = np.ones(cols)
                # out += S rows, S (rows, cols) with S[target[c], c] = 1: scipy's kernel, without its fresh output.
                _csc_matvecs(self._rows, cols, k, self._unit_ptr[: cols + 1], target, self._units[:cols],
                             rows.reshape(-1), out.reshape(-1))
            else:  # pragma: no cover - scipy without its private kernels
                S = sp.csc_matrix((np.ones(cols), target, np.arange(cols + 1)), shape=(self._rows, cols))
                out += S @ rows.reshape(cols, k)
        return out[: self.nnz // k].reshape(-1), out[self.nnz // k: self._rows - 1].reshape(-1)

    def assemble_rows(self, add_rows: Callable[[np.ndarray, np.ndarray], None]) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and g (n,) from add_rows(target, out), which adds each edge's k-rows (the layout of
        `assemble_edge_blocks`' chunks, edges in `edge_order`) into out (rows, k) at rows target (E, 3k + 2) (a
        compiled pass: `EdgeBlocks.add_rows`). Both are views of one buffer, overwritten by the next assembly."""
        k = self.k
        if self._out is None:
            self._out = np.zeros((self._rows, k))
        else:
            self._out.fill(0.0)
        add_rows(self._target.reshape(-1, 3 * k + 2), self._out)
        out = self._out
        return out[: self.nnz // k].reshape(-1), out[self.nnz // k: self._rows - 1].reshape(-1)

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
            with _serial_openmp():
                try:
                    H = self._assembled_lower
                    if H is None or not _same_memory(H.data, data):
                        H = self._lower(data)
                    self._factor.cholesky_inplace(H)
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
