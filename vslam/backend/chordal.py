"""Chordal initialisation (Carlone, Tron, Daniilidis, Dellaert, ICRA 2015): rotations first, then translations.

1. Relax SO(d) to R^{dxd}: minimise Σ κ_ij ||R_j - R_i Z^R_ij||_F^2, a sparse LINEAR least-squares problem. Written
   on the columns of R_i^T (the rows of R_i) it splits into d identical systems c_j = (Z^R_ij)^T c_i with d
   right-hand sides; the fixed nodes (or the first node) anchor the gauge.
2. Project each estimate to the nearest rotation (SVD).
3. With rotations fixed, translations solve the linear problem Σ τ_ij ||t_j - t_i - R_i t_ij||^2.
κ and τ are the mean diagonal of the rotation and translation blocks of each edge's information matrix.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vslam.backend.graph import PoseGraph
from vslam.errors import VslamError


def _project_to_rotations(M: np.ndarray) -> np.ndarray:
    """Nearest rotations (N, d, d) to arbitrary (N, d, d) matrices in the Frobenius norm."""
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[:, -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[:, None, :]) @ Vt


def _weighted_difference_system(
    num_nodes: int, d: int, i: np.ndarray, j: np.ndarray, A_i: np.ndarray, weight: np.ndarray, known: np.ndarray
) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csr_matrix, sp.dia_matrix]:
    """Blocks N_uu, N_uk of the normal matrix of Σ w ||x_j - A_i x_i - r||^2 (unknown/known nodes), J and W.

    x has d entries per node; the caller forms the right-hand side from J^T W r.
    """
    E = len(i)
    r = np.arange(d)
    # Each edge: residual rows = x_j - A_i x_i; Jacobian blocks +I (at j) and -A_i (at i).
    rows = np.concatenate([np.repeat(np.arange(E) * d, d) + np.tile(r, E), (np.arange(E)[:, None, None] * d
                           + r[None, :, None] + np.zeros((1, 1, d), int)).ravel()])
    cols = np.concatenate([(j[:, None] * d + r).ravel(), (i[:, None, None] * d + r[None, None, :]
                           + np.zeros((1, d, 1), int)).ravel()])
    vals = np.concatenate([np.ones(E * d), (-A_i).ravel()])
    J = sp.csr_matrix((vals, (rows, cols)), shape=(E * d, num_nodes * d))
    W = sp.diags(np.repeat(weight, d))
    N = (J.T @ W @ J).tocsc()
    unknown_scalar = np.flatnonzero(np.repeat(~known, d))
    known_scalar = np.flatnonzero(np.repeat(known, d))
    return N[unknown_scalar][:, unknown_scalar].tocsc(), N[unknown_scalar][:, known_scalar].tocsc(), J, W


def chordal_initialization(graph: PoseGraph) -> np.ndarray:
    """Initial poses (N, d, d) for `graph` from its edges alone (rotations by chordal relaxation, then translations)."""
    dim = graph.dim
    e = graph.edges()
    N = graph.num_nodes
    known = graph.fixed_mask
    if not known.any():
        known = known.copy()
        known[0] = True
    anchor = graph.poses[known]
    if len(e) == 0:
        raise VslamError("chordal initialisation needs at least one edge in the pose graph")
    rot = slice(0, 3) if dim == 3 else slice(2, 3)
    trans = slice(3, 6) if dim == 3 else slice(0, 2)
    kappa = np.mean(np.diagonal(e.information[:, rot, rot], axis1=1, axis2=2), axis=1)
    tau = np.mean(np.diagonal(e.information[:, trans, trans], axis1=1, axis2=2), axis=1)
    Rz = e.measurements[:, :dim, :dim]
    tz = e.measurements[:, :dim, dim]

    # Rotations: unknown c_i = columns of R_i^T, edge residual c_j - Rz^T c_i (one system, d right-hand sides).
    Nuu, Nuk, J, W = _weighted_difference_system(N, dim, e.i, e.j, np.swapaxes(Rz, 1, 2), kappa, known)
    C_known = np.swapaxes(anchor[:, :dim, :dim], 1, 2).reshape(-1, dim)  # stacked columns of R^T, (Nk*d, d)
    try:
        lu = sla.splu(Nuu)
    except RuntimeError as exc:
        raise VslamError("chordal initialisation: the pose graph is not connected to its fixed node(s)") from exc
    C_unknown = lu.solve(-(Nuk @ C_known))
    C = np.zeros((N * dim, dim))
    C[np.repeat(~known, dim)] = C_unknown
    C[np.repeat(known, dim)] = C_known
    R = _project_to_rotations(np.swapaxes(C.reshape(N, dim, dim), 1, 2))
    R[known] = anchor[:, :dim, :dim]

    # Translations: residual t_j - t_i - R_i t_ij, rotations now fixed.
    eye = np.broadcast_to(np.eye(dim), (len(e), dim, dim))
    Nuu, Nuk, J, W = _weighted_difference_system(N, dim, e.i, e.j, eye, tau, known)
    rhs_edges = np.einsum("eab,eb->ea", R[e.i], tz).ravel()
    t_known = anchor[:, :dim, dim].ravel()
    unknown_scalar = np.flatnonzero(np.repeat(~known, dim))
    b = (J.T @ (W @ rhs_edges))[unknown_scalar] - Nuk @ t_known
    t_unknown = sla.splu(Nuu).solve(b)
    t = np.zeros(N * dim)
    t[unknown_scalar] = t_unknown
    t[np.repeat(known, dim)] = t_known
    poses = np.zeros((N, dim + 1, dim + 1))
    poses[:, :dim, :dim] = R
    poses[:, :dim, dim] = t.reshape(N, dim)
    poses[:, dim, dim] = 1.0
    return poses
