"""Per-edge normal-equation blocks of the between factors, computed into buffers that live as long as the problem.

For an edge with error e = Log(Z^-1 X_i^-1 X_j), Jacobians Jj = Jr^-1(e) and Ji = -Jl^-1(e) Ad(Z^-1) (`blocks`)
and information Ω: H_ii = Ji^T Ω Ji, H_jj = Jj^T Ω Jj, H_ji = Jj^T Ω Ji, g_i = Ji^T Ω e, g_j = Jj^T Ω e.
Edges may be used reversed (`orient`), with the information transformed so that the cost term is the same.
The blocks and gradients go into one (E, 3k + 2, k) array whose rows the sparse assembly adds as they are.

Why buffers: every temporary of a pose graph is an (E, 6, 6) array of a few MB. Allocated afresh, glibc hands each
one back to the kernel when it is freed and the next allocation page-faults it in again (with transparent huge
pages, zeroing 2 MB pages): measured on parking-garage (6275 edges), 15 ms per linearisation with fresh arrays vs
12 ms with the allocator told to keep its memory, which is what writing into persistent buffers achieves without
touching process-wide settings. The Jacobians' work arrays are also chunk-sized (`CHUNK_EDGES`), which keeps
them in cache. SE(3) has the series fast path for Jr^-1; SE(2) graphs (3x3 blocks, already faster than GTSAM) use
the group's plain functions and the same output layout.
"""

from __future__ import annotations

import numpy as np

from vslam.backend.fast_se3 import se3_log_fast
from vslam.backend.residuals import Group
from vslam.geometry.jacobians import se3_right_jacobian_inverse_into

CHUNK_EDGES = 1024  # edges per chunk of the linearisation (see EdgeBlocks.blocks)


class EdgeBlocks:
    """Errors and normal-equation blocks of E between factors (node indices i, j, inverse measurements Z_inv,
    information (E, k, k))."""

    def __init__(
        self, group: Group, i: np.ndarray, j: np.ndarray, Z_inv: np.ndarray, information: np.ndarray
    ) -> None:
        self.group = group
        self.i, self.j, self.Z_inv, self.information = i, j, Z_inv, information
        self._flipped: np.ndarray | None = None
        self._unflip: np.ndarray | None = None
        self._minus_ad_z_inv: np.ndarray | None = None  # -Ad(Z^-1) (E, k, k), built on the first linearisation
        self.E, self.k = len(i), 6 if group.dim == 3 else 3
        self._buffers: dict[str, np.ndarray] = {}

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A persistent float64 work array (allocated on first use, zero-initialised)."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = self._buffers[name] = np.zeros(shape)
        return buf

    def relative_poses(self, poses: np.ndarray) -> np.ndarray:
        """D = X_i^-1 X_j (E, d, d) of every edge; a buffer, overwritten by the next call."""
        if self.group.dim != 3:
            return self.group.inverse(poses[self.i]) @ poses[self.j]
        E = self.E
        Xi = self._buffer("Xi", (E, 4, 4))
        Xj = self._buffer("Xj", (E, 4, 4))
        np.take(poses, self.i, axis=0, out=Xi)
        np.take(poses, self.j, axis=0, out=Xj)
        # X_i^-1 X_j = [R_i^T R_j, R_i^T (t_j - t_i)]: one 3x4 product after moving t_j by -t_i.
        Xj[:, :3, 3] -= Xi[:, :3, 3]
        D = self._buffer("D", (E, 4, 4))
        np.matmul(np.swapaxes(Xi[:, :3, :3], 1, 2), Xj[:, :3, :], out=D[:, :3, :])
        D[:, 3, 3] = 1.0
        return D

    def errors(self, D: np.ndarray) -> np.ndarray:
        """Errors e = Log(Z^-1 D) (E, k) (a new array) from relative poses D (E, d, d)."""
        if self.group.dim != 3:
            return self.group.log(self.Z_inv @ D)
        M = self._buffer("Xj", (self.E, 4, 4))  # free once D is computed
        np.matmul(self.Z_inv, D, out=M)
        return se3_log_fast(M)

    def orient(self, flipped: np.ndarray) -> None:
        """Use the edges where flipped (E,) is True reversed (the assembly wants every edge oriented one way,
        `NormalEquations.flipped`), as the SAME cost term: (j, i) with measurement Z^-1 has the matrix
        Z X_j^-1 X_i = Z E^-1 Z^-1, so its error is e' = -Ad(Z) e exactly, and information
        Ω' = Ad(Z^-1)^T Ω Ad(Z^-1) gives e'^T Ω' e' = e^T Ω e."""
        if not np.any(flipped):
            return
        self.i, self.j = np.where(flipped, self.j, self.i), np.where(flipped, self.i, self.j)
        Z_inv_f = self.Z_inv[flipped]
        Ad = self.group.adjoint(Z_inv_f)  # Ad(Z^-1)
        self.Z_inv = self.Z_inv.copy()
        self.Z_inv[flipped] = self.group.inverse(Z_inv_f)
        self.information = self.information.copy()
        self.information[flipped] = np.swapaxes(Ad, 1, 2) @ self.information[flipped] @ Ad
        self._flipped, self._unflip = flipped, -Ad  # e = -Ad(Z^-1) e'
        self._minus_ad_z_inv = None

    def public_errors(self, e: np.ndarray) -> np.ndarray:
        """Errors (E, k) of the edges as given, from those of the oriented edges."""
        if self._flipped is None:
            return e
        out = e.copy()
        out[self._flipped] = (self._unflip @ e[self._flipped][:, :, None])[:, :, 0]
        return out

    def blocks(self, e: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """Each edge's normal-equation blocks at errors e (E, k) with information Ω (E, k, k), in one buffer
        W (E, 3k + 2, k) of k-rows: the rows of H_ji and H_jj interleaved, g_i^T, g_j^T, then the rows of H_ii
        (the layout `NormalEquations.assemble_edge_blocks` reads).

        Ji = -Jr^-1(e) Ad(X_j^-1 X_i) = -Jl^-1(e) Ad(Z^-1), because X_j^-1 X_i = Exp(-e) Z^-1 and
        Jr^-1(e) Ad(Exp(-e)) = Jl^-1(e): Ad(Z^-1) is a constant of the edge, and Jl^-1(e) comes with Jr^-1(e) from
        the same series, so no adjoint of the relative pose is built per iteration.

        Computed CHUNK_EDGES edges at a time, so that the work arrays stay in the 2 MB L2 cache: measured in one
        process, interleaved, parking-garage (6275 edges) median 6.8 ms per linearisation in chunks of 1024 vs
        7.7 ms in one go (512: 7.4, 2048: 6.9), sphere2500 7.4 vs 7.4.
        """
        E = self.E
        if self._minus_ad_z_inv is None:
            self._minus_ad_z_inv = -self.group.adjoint(self.Z_inv)
        W = self._buffer("W", (E, 3 * self.k + 2, self.k))
        for c0 in range(0, E, CHUNK_EDGES):
            c1 = min(E, c0 + CHUNK_EDGES)
            self._chunk_blocks(e[c0:c1], omega[c0:c1], self._minus_ad_z_inv[c0:c1], W[c0:c1])
        return W

    def _chunk_blocks(self, e: np.ndarray, omega: np.ndarray, minus_ad_z_inv: np.ndarray, W: np.ndarray) -> None:
        """`blocks` of a chunk of edges: errors (C, k), information and -Ad(Z^-1) (C, k, k), into W (C, 3k + 2, k)."""
        C, k = len(e), self.k
        rows = min(self.E, CHUNK_EDGES)
        J = self._buffer("J", (rows, k, 2 * k + 1))[:C]  # [Ji | Jj | e]
        OJ = self._buffer("OJ", (rows, k, 2 * k))[:C]
        Jl = OJ.reshape(-1)[: C * k * k].reshape(C, k, k)  # OJ's memory, free until Ji is computed
        if self.group.dim == 3:
            # W is free until the products below: its memory doubles as the series' three work arrays.
            work = W.reshape(-1)[: 3 * C * 36].reshape(3, C, 6, 6)
            se3_right_jacobian_inverse_into(e, work[0], work[1], work[2], J[:, :, k: 2 * k], out_left=Jl)
        else:
            J[:, :, k: 2 * k] = self.group.jr_inverse(e)
            Jl[:] = self.group.jr_inverse(-e)
        np.matmul(Jl, minus_ad_z_inv, out=J[:, :, :k])
        J[:, :, 2 * k] = e
        # [Jj | e]^T Ω [Ji | Jj] = [[H_ji, H_jj], [g_i^T, g_j^T]] and H_ii = Ji^T (Ω Ji): with Ji, four batched
        # products in all (numpy's per-matrix overhead, not the flops, dominates these 6x6 products).
        np.matmul(omega, J[:, :, : 2 * k], out=OJ)
        top = W.reshape(C, -1)[:, : (2 * k + 2) * k].reshape(C, k + 1, 2 * k)  # a view: splits contiguous rows
        np.matmul(np.swapaxes(J[:, :, k:], 1, 2), OJ, out=top)
        np.matmul(np.swapaxes(J[:, :, :k], 1, 2), OJ[:, :, :k], out=W[:, 2 * k + 2:])
