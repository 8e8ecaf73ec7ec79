"""Per-edge normal-equation blocks of the between factors, computed into buffers that live as long as the problem.

For an edge with error e = Log(Z^-1 X_i^-1 X_j), Jacobians Jj = Jr^-1(e) and Ji = -Jl^-1(e) Ad(Z^-1) (`blocks`)
and information Ω: H_ii = Ji^T Ω Ji, H_jj = Jj^T Ω Jj, H_ji = Jj^T Ω Ji, g_i = Ji^T Ω e, g_j = Jj^T Ω e.
Edges may be used reversed (`orient`): the same cost term with the Jacobians of its two ends exchanged.
The blocks and gradients go, a chunk of edges at a time, into one (C, 3k + 2, k) array whose rows the sparse
assembly adds as they are. The optimiser uses the compiled single passes of `graph_kernels` (`squared_errors`,
`add_rows`); the numpy rows here (`squared_errors_reference`, `blocks`) are their tested reference.

Why buffers: every temporary of a pose graph is an (E, 6, 6) array of a few MB. Allocated afresh, glibc hands each
one back to the kernel when it is freed and the next allocation page-faults it in again (with transparent huge
pages, zeroing 2 MB pages): measured on parking-garage (6275 edges), 15 ms per linearisation with fresh arrays vs
12 ms with the allocator told to keep its memory, which is what writing into persistent buffers achieves without
touching process-wide settings. The Jacobians' work arrays are also chunk-sized (`CHUNK_EDGES`), which keeps
them in cache. SE(3) has the series fast path for Jr^-1; SE(2) graphs (3x3 blocks, already faster than GTSAM) use
the group's plain functions and the same output layout.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from vslam.backend import graph_kernels
from vslam.backend.fast_se3 import se3_jacobians_inverse_into, se3_log_fast
from vslam.backend.information import sqrt_information as _sqrt_information
from vslam.backend.residuals import Group

CHUNK_EDGES = 1024  # edges per chunk of the linearisation (see EdgeBlocks.blocks)
_ARENA_NAMES = frozenset(("Xi", "Xj", "D", "W", "J", "OJ"))  # work arrays sharing one arena (EdgeBlocks._buffer)


class EdgeBlocks:
    """Errors and normal-equation blocks of E between factors (node indices i, j, inverse measurements Z_inv,
    information (E, k, k))."""

    def __init__(
        self, group: Group, i: np.ndarray, j: np.ndarray, Z_inv: np.ndarray, information: np.ndarray,
        sqrt_information: np.ndarray | None = None,
    ) -> None:
        """Edges with node indices i, j (E,), inverse measurements Z_inv (E, d, d), information Ω (E, k, k) and its
        upper-triangular factor R (E, k, k), Ω = R^T R (computed here when not given; Ω must be positive definite)."""
        self.group = group
        self.i, self.j = i, j
        if sqrt_information is None:
            sqrt_information, failed = _sqrt_information(information)
            if failed.any():
                first = int(np.flatnonzero(failed)[0])
                raise np.linalg.LinAlgError(f"information of edge {first} is not positive definite")
        # The per-edge matrices stay in the given order (`orient` reorders only i, j): the compiled passes read
        # them through `edge_index`, so no (E, k, k) copy is made (parking-garage: 6.4 ms of page faults for
        # reordered copies of Z^-1, Ω and R on a loaded machine).
        self._given = {"Z_inv": Z_inv, "information": information, "sqrt_information": sqrt_information}
        self._reordered: dict[str, np.ndarray] = {}
        self._order: np.ndarray | None = None  # edge order (`orient`); None: as given
        self._edge_index: np.ndarray | None = None  # given index of each edge in this object's order
        self.num_forward = len(i)  # edges before the first reversed one
        self._minus_ad_z_inv: np.ndarray | None = None  # -Ad(Z^-1) (E, k, k), given order (`_minus_ad`)
        self._ones: np.ndarray | None = None  # unit edge weights (E,) for `add_rows`
        self.E, self.k = len(i), 6 if group.dim == 3 else 3
        self._buffers: dict[str, np.ndarray] = {}
        self._views: dict[str, np.ndarray] | None = None  # work arrays in one shared arena (`_buffer`)

    def _in_order(self, name: str) -> np.ndarray:
        """A per-edge array of the constructor in this object's edge order (a copy, made once, when reordered)."""
        given = self._given[name]
        if self._order is None:
            return given
        if name not in self._reordered:
            self._reordered[name] = given[self._order]
        return self._reordered[name]

    Z_inv = property(lambda self: self._in_order("Z_inv"), doc="Inverse measurements (E, d, d), this order.")
    information = property(lambda self: self._in_order("information"), doc="Information Ω (E, k, k), this order.")
    sqrt_information = property(lambda self: self._in_order("sqrt_information"),
                                doc="Upper-triangular R (E, k, k), Ω = R^T R, this order.")

    @property
    def edge_index(self) -> np.ndarray:
        """Index (E,) into the constructor's per-edge arrays of each edge in this object's order (int64)."""
        if self._edge_index is None:
            self._edge_index = np.arange(self.E, dtype=np.int64) if self._order is None else self._order
        return self._edge_index

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A persistent float64 work array (contents undefined until written).

        The relative poses' arrays (Xi, Xj, D: used only within `relative_poses` and `errors`) and the
        linearisation's (W, J, OJ: only within `blocks`) are views of ONE arena, as the two groups are never in use
        at once: 2.2 MB less memory to page in per optimisation (parking-garage: ~360 fewer page faults)."""
        if name in _ARENA_NAMES:
            if self._views is None:
                self._views = self._arena_views()
            buf = self._views[name]
            if buf.shape != shape:
                raise ValueError(f"work array {name}: shape {shape}, the arena holds {buf.shape}")
            return buf
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = self._buffers[name] = np.zeros(shape)
        return buf

    def _arena_views(self) -> dict[str, np.ndarray]:
        """Views of one zeroed arena: the relative poses' arrays one after another, and from its start again the
        linearisation's chunk arrays (the layouts `relative_poses`, `errors` and `blocks` use)."""
        E, k, C = self.E, self.k, min(self.E, CHUNK_EDGES)
        groups = (
            (("Xi", (E, 4, 4)), ("Xj", (E, 4, 4)), ("D", (E, 4, 4))) if self.group.dim == 3 else (),
            (("W", (C, 3 * k + 2, k)), ("J", (C, k, 2 * k + 1)), ("OJ", (C, k, 2 * k))),
        )
        arena = np.zeros(max(sum(int(np.prod(shape)) for _, shape in group) for group in groups))
        views = {}
        for group in groups:
            offset = 0
            for name, shape in group:
                size = int(np.prod(shape))
                views[name] = arena[offset: offset + size].reshape(shape)
                offset += size
        return views

    def relative_poses(self, poses: np.ndarray) -> np.ndarray:
        """D = X_i^-1 X_j (E, d, d) of every edge; a buffer, overwritten by the next call (or by `blocks`)."""
        if self.group.dim != 3:
            return self.group.inverse(poses[self.i]) @ poses[self.j]
        E = self.E
        Xi, Xj, D = (self._buffer(name, (E, 4, 4)) for name in ("Xi", "Xj", "D"))
        return _relative_poses_into(poses, self.i, self.j, Xi, Xj, D)

    def errors(self, D: np.ndarray) -> np.ndarray:
        """Errors e = Log(Z^-1 D) (E, k) (a new array) from relative poses D (E, d, d)."""
        if self.group.dim != 3:
            return self.group.log(self.Z_inv @ D)
        M = self._buffer("Xj", (self.E, 4, 4))  # free once D is computed
        np.matmul(self.Z_inv, D, out=M)
        return se3_log_fast(M)

    def squared_errors(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Errors e = Log(Z^-1 X_i^-1 X_j) (E, k) and squared whitened errors |R e|^2 = e^T Ω e (E,) at poses
        (N, d, d), in this object's edge order (new arrays): a sum of squares, never negative. One compiled pass
        (`graph_kernels`; parking-garage 0.9 vs 2.9 ms for `squared_errors_reference`, M3500 0.3 vs 2.0 ms)."""
        e, s = np.empty((self.E, self.k)), np.empty(self.E)
        kernel = graph_kernels.se3_squared_errors if self.group.dim == 3 else graph_kernels.se2_squared_errors
        kernel(np.ascontiguousarray(poses, dtype=np.float64), self.i, self.j, self.edge_index, self._given["Z_inv"],
               self._given["sqrt_information"], e, s)
        return e, s

    def squared_errors_reference(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`squared_errors` by numpy rows (the compiled pass's tested reference). All edges at once: in chunks
        (as `blocks`) the ~25 numpy calls per chunk cost more than the cache gains (parking-garage 2.1 vs 1.7 ms)."""
        e = self.errors(self.relative_poses(poses))
        return e, whitened_squares(self.sqrt_information, e)

    def add_rows(self, e: np.ndarray, weights: np.ndarray | None, target: np.ndarray, out: np.ndarray) -> None:
        """Add every edge's normal-equation k-rows at errors e (E, k), each edge's Ω scaled by weights (E,) (all 1
        when None), into out (rows, k) at target (E, 3k + 2) (the layout of `blocks`, whose numpy rows are this
        compiled pass's tested reference: parking-garage 3.6 vs 7.8 ms, M3500 1.0 vs 4.1 ms)."""
        if weights is None:
            if self._ones is None:
                self._ones = np.ones(self.E)
            weights = self._ones
        kernel = graph_kernels.se3_add_edge_rows if self.group.dim == 3 else graph_kernels.se2_add_edge_rows
        kernel(np.ascontiguousarray(e), self.edge_index, self._given["sqrt_information"], self._minus_ad(),
               np.ascontiguousarray(weights, dtype=np.float64), self.num_forward, target, out)

    def _minus_ad(self) -> np.ndarray:
        """-Ad(Z^-1) (E, k, k) in the given edge order, built on the first linearisation."""
        if self._minus_ad_z_inv is None:
            self._minus_ad_z_inv = -self.group.adjoint(self._given["Z_inv"])
        return self._minus_ad_z_inv

    def orient(self, flipped: np.ndarray, order: np.ndarray) -> None:
        """Use the edges where flipped (E,) is True reversed (the assembly wants every edge oriented one way,
        `NormalEquations.flipped`): the same cost term seen from j, whose Jacobians are those of (i, j) exchanged.
        Edges are kept in `order` (E,), all those used as given first: errors then come in that order
        (`public` restores the given one), and each chunk of `blocks` is all given or all reversed."""
        self.num_forward = int(len(flipped) - np.count_nonzero(flipped))
        if self.num_forward == len(flipped):
            return  # nothing reversed: the given order already is the assembly order
        self._order = np.ascontiguousarray(order, dtype=np.int64)
        self.i, self.j = self.i[order], self.j[order]
        self._reordered.clear()
        self._edge_index = None

    def public(self, x: np.ndarray) -> np.ndarray:
        """Per-edge values (E, ...) in the edges' given order, from values in this object's order (`orient`)."""
        if self._order is None:
            return x
        out = np.empty_like(x)
        out[self._order] = x
        return out

    def internal(self, x: np.ndarray) -> np.ndarray:
        """Per-edge values (E, ...) in this object's order (`orient`), from values in the given order."""
        return x if self._order is None else x[self._order]

    def blocks(self, e: np.ndarray, omega: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        """Each edge's normal-equation blocks at errors e (E, k) with information Ω (E, k, k), chunk by chunk:
        (first edge, W (C, 3k + 2, k)) of k-rows: the rows of H_ji and H_jj interleaved, g_i^T, g_j^T, then the
        rows of H_ii (the layout `NormalEquations.assemble_edge_blocks` reads). W is one buffer, overwritten by
        the next chunk: consume each chunk before asking for the next.

        Ji = -Jr^-1(e) Ad(X_j^-1 X_i) = -Jl^-1(e) Ad(Z^-1), because X_j^-1 X_i = Exp(-e) Z^-1 and
        Jr^-1(e) Ad(Exp(-e)) = Jl^-1(e): Ad(Z^-1) is a constant of the edge, and Jl^-1(e) comes with Jr^-1(e) from
        the same series, so no adjoint of the relative pose is built per iteration.

        Computed CHUNK_EDGES edges at a time, so that the work arrays stay in the 2 MB L2 cache: measured in one
        process, interleaved, parking-garage (6275 edges) median 6.8 ms per linearisation in chunks of 1024 vs
        7.7 ms in one go (512: 7.4, 2048: 6.9), sphere2500 7.4 vs 7.4.
        """
        E = self.E
        minus_ad = self._minus_ad()
        if self._order is not None:
            minus_ad = minus_ad[self._order]
        W = self._buffer("W", (min(E, CHUNK_EDGES), 3 * self.k + 2, self.k))
        # Chunks run over all edges: the one holding the first reversed edge has both kinds (`_chunk_blocks`
        # handles them in one pass), so a small graph is one chunk, not one per orientation (smallGrid3D, 297
        # edges: the Jacobians' ~60 numpy calls once instead of twice per linearisation).
        for c0 in range(0, E, CHUNK_EDGES):
            c1 = min(E, c0 + CHUNK_EDGES)
            split = min(max(self.num_forward - c0, 0), c1 - c0)
            self._chunk_blocks(e[c0:c1], omega[c0:c1], minus_ad[c0:c1], W[: c1 - c0], split)
            yield c0, W[: c1 - c0]

    def _chunk_blocks(
        self, e: np.ndarray, omega: np.ndarray, minus_ad_z_inv: np.ndarray, W: np.ndarray, split: int | None = None,
    ) -> None:
        """`blocks` of a chunk of edges: errors (C, k), information and -Ad(Z^-1) (C, k, k), into W (C, 3k + 2, k).
        The chunk's first `split` edges (all when None) are used as given, J = [Ji | Jj]; the others reversed
        (`orient`): J = [Jj | Ji], so that their blocks below are those of (j, i), i.e. the rows of H_ij interleaved
        with those of H_ii, g_j, g_i, then the rows of H_jj. Only where Ji and Jj go differs: the Jacobians'
        series runs once over the whole chunk."""
        C, k = len(e), self.k
        s = C if split is None else split
        rows = min(self.E, CHUNK_EDGES)
        J = self._buffer("J", (rows, k, 2 * k + 1))[:C]  # [Ji | Jj | e], reversed: [Jj | Ji | e]
        first, second = slice(0, k), slice(k, 2 * k)
        OJ = self._buffer("OJ", (rows, k, 2 * k))[:C]
        Jl = OJ.reshape(-1)[: C * k * k].reshape(C, k, k)  # OJ's memory, free until Ji is computed
        # Jj = Jr^-1(e) into the second slot of every edge, then moved to the first for the reversed ones.
        if self.group.dim == 3:
            # W is free until the products below: its memory doubles as the Jacobians' work arrays.
            se3_jacobians_inverse_into(e, J[:, :, second], Jl, work=W.reshape(-1)[: 2 * 36 * C].reshape(2, 6, 6, C))
        else:
            J[:, :, second] = self.group.jr_inverse(e)
            Jl[:] = self.group.jr_inverse(-e)
        if s < C:
            J[s:, :, first] = J[s:, :, second]
            np.matmul(Jl[s:], minus_ad_z_inv[s:], out=J[s:, :, second])
        if s > 0:
            np.matmul(Jl[:s], minus_ad_z_inv[:s], out=J[:s, :, first])
        J[:, :, 2 * k] = e
        # [Jj | e]^T Ω [Ji | Jj] = [[H_ji, H_jj], [g_i^T, g_j^T]] and H_ii = Ji^T (Ω Ji): with Ji, four batched
        # products in all (numpy's per-matrix overhead, not the flops, dominates these 6x6 products).
        np.matmul(omega, J[:, :, : 2 * k], out=OJ)
        top = W.reshape(C, -1)[:, : (2 * k + 2) * k].reshape(C, k + 1, 2 * k)  # a view: splits contiguous rows
        np.matmul(np.swapaxes(J[:, :, k:], 1, 2), OJ, out=top)
        np.matmul(np.swapaxes(J[:, :, :k], 1, 2), OJ[:, :, :k], out=W[:, 2 * k + 2:])


def _relative_poses_into(
    poses: np.ndarray, i: np.ndarray, j: np.ndarray, Xi: np.ndarray, Xj: np.ndarray, D: np.ndarray
) -> np.ndarray:
    """D = X_i^-1 X_j (E, 4, 4) for SE(3) poses (N, 4, 4) and node indices i, j (E,), through work arrays Xi, Xj."""
    np.take(poses, i, axis=0, out=Xi)
    np.take(poses, j, axis=0, out=Xj)
    # X_i^-1 X_j = [R_i^T R_j, R_i^T (t_j - t_i)]: one 3x4 product after moving t_j by -t_i.
    Xj[:, :3, 3] -= Xi[:, :3, 3]
    np.matmul(np.swapaxes(Xi[:, :3, :3], 1, 2), Xj[:, :3, :], out=D[:, :3, :])
    D[:, 3, :3] = 0.0
    D[:, 3, 3] = 1.0
    return D


def whitened_squares(sqrt_information: np.ndarray, e: np.ndarray) -> np.ndarray:
    """|R e|^2 per edge (E,) for square-root information R (E, k, k) and errors (E, k): e^T Ω e as a sum of
    squares of whitened errors, so non-negative by construction (0.13 ms more than `quadratic_forms` on
    parking-garage's 6275 edges)."""
    r = (sqrt_information @ e[:, :, None])[:, :, 0]
    return np.einsum("ij,ij->i", r, r)


def quadratic_forms(omega: np.ndarray, e: np.ndarray) -> np.ndarray:
    """e^T Ω e per edge (E,) for information (E, k, k) and errors (E, k): batched matmuls, (1 x k)(k x k)(k x 1)
    (parking-garage 0.25 ms, against 0.47 for a product and a row sum, several ms for einsum)."""
    return (e[:, None, :] @ omega @ e[:, :, None])[:, 0, 0]
