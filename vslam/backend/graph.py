"""PoseGraph: SE(3) or SE(2) nodes, relative-pose edges with full information matrices, edge kinds, fixed nodes.

Conventions (DESIGN.md): a node holds a pose X_i (T_w_i, 4x4 for SE(3), 3x3 for SE(2)); an edge (i, j) holds the
measurement Z_ij ≈ X_i^-1 X_j and an information matrix Ω_ij in OUR tangent order, which is GTSAM's:
[omega, v] (rotation first) for SE(3), [vx, vy, theta] for SE(2). The error is e_ij = Log(Z_ij^-1 X_i^-1 X_j) and
the cost 1/2 Σ ρ(e^T Ω e). Fixed nodes are not optimised (the gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EDGE_KINDS = ("odometry", "loop")


@dataclass(frozen=True)
class EdgeArrays:
    """All edges of a graph as arrays: node indices (E,), measurements (E,d,d), information (E,k,k), is_loop (E,)."""

    i: np.ndarray
    j: np.ndarray
    measurements: np.ndarray
    information: np.ndarray
    is_loop: np.ndarray

    def __len__(self) -> int:
        return int(self.i.shape[0])


class PoseGraph:
    """A pose graph of SE(3) (dim=3) or SE(2) (dim=2) poses; nodes keep their insertion order."""

    def __init__(self, dim: int = 3) -> None:
        if dim not in (2, 3):
            raise ValueError(f"PoseGraph dim must be 2 (SE(2)) or 3 (SE(3)), got {dim}")
        self.dim = dim
        self._ids: list[int] = []
        self._index: dict[int, int] = {}
        self._pose_chunks: list[np.ndarray] = []
        self._fixed: set[int] = set()
        self._edge_chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._poses_cache: np.ndarray | None = None
        self._edges_cache: EdgeArrays | None = None

    # -- sizes -------------------------------------------------------------------------------------------------
    @property
    def matrix_size(self) -> int:
        """Side of a pose matrix: 4 for SE(3), 3 for SE(2)."""
        return self.dim + 1

    @property
    def tangent_dim(self) -> int:
        """Degrees of freedom per node: 6 for SE(3), 3 for SE(2)."""
        return 6 if self.dim == 3 else 3

    @property
    def num_nodes(self) -> int:
        """Number of nodes."""
        return len(self._ids)

    @property
    def num_edges(self) -> int:
        """Number of edges."""
        return sum(len(c[0]) for c in self._edge_chunks)

    @property
    def node_ids(self) -> list[int]:
        """Node ids in insertion order (index k of `poses` belongs to node_ids[k])."""
        return list(self._ids)

    def index_of(self, node_id: int) -> int:
        """Row of node `node_id` in `poses`."""
        return self._index[int(node_id)]

    def has_node(self, node_id: int) -> bool:
        """Whether a node with this id exists."""
        return int(node_id) in self._index

    # -- building ----------------------------------------------------------------------------------------------
    def add_node(self, node_id: int, T: np.ndarray, fixed: bool = False) -> None:
        """Add node `node_id` with pose T (4x4 T_w_i for SE(3), 3x3 for SE(2)); fixed nodes stay put."""
        self.add_nodes(np.array([node_id]), np.asarray(T, dtype=np.float64)[None], fixed=fixed)

    def add_nodes(self, node_ids: np.ndarray, poses: np.ndarray, fixed: bool = False) -> None:
        """Add many nodes at once: ids (N,) and poses (N, d, d)."""
        node_ids = np.asarray(node_ids, dtype=np.int64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64)
        m = self.matrix_size
        if poses.shape != (len(node_ids), m, m):
            raise ValueError(f"poses must have shape ({len(node_ids)}, {m}, {m}) for SE({self.dim}), got {poses.shape}")
        for nid in node_ids.tolist():
            if nid in self._index:
                raise ValueError(f"node {nid} already exists")
            self._index[nid] = len(self._ids)
            self._ids.append(nid)
            if fixed:
                self._fixed.add(nid)
        self._pose_chunks.append(poses.copy())
        self._poses_cache = None

    def add_edge(
        self, i: int, j: int, Z_ij: np.ndarray, information: np.ndarray, kind: str = "odometry"
    ) -> None:
        """Add edge i -> j with measurement Z_ij ≈ X_i^-1 X_j and information (6x6 [rot, trans] / 3x3 [x, y, th])."""
        self.add_edges(
            np.array([i]), np.array([j]), np.asarray(Z_ij, dtype=np.float64)[None],
            np.asarray(information, dtype=np.float64)[None], kind=kind,
        )

    def add_edges(
        self,
        i: np.ndarray,
        j: np.ndarray,
        Z: np.ndarray,
        information: np.ndarray,
        kind: str | np.ndarray = "odometry",
    ) -> None:
        """Add many edges: node ids i, j (E,), measurements (E, d, d), information (E, k, k), kind str or (E,) bools."""
        i = np.asarray(i, dtype=np.int64).reshape(-1)
        j = np.asarray(j, dtype=np.int64).reshape(-1)
        Z = np.asarray(Z, dtype=np.float64)
        information = np.asarray(information, dtype=np.float64)
        m, k = self.matrix_size, self.tangent_dim
        if Z.shape != (len(i), m, m) or information.shape != (len(i), k, k) or len(j) != len(i):
            raise ValueError(
                f"edges need i, j (E,), Z (E,{m},{m}) and information (E,{k},{k}); got {i.shape}, {j.shape}, "
                f"{Z.shape}, {information.shape}"
            )
        if isinstance(kind, str):
            if kind not in EDGE_KINDS:
                raise ValueError(f"edge kind must be one of {EDGE_KINDS}, got {kind!r}")
            is_loop = np.full(len(i), kind == "loop")
        else:
            is_loop = np.asarray(kind, dtype=bool).reshape(-1)
        self._edge_chunks.append((i, j, Z.copy(), information.copy(), is_loop))
        self._edges_cache = None

    def fix(self, node_id: int, fixed: bool = True) -> None:
        """Mark node `node_id` as fixed (not optimised) or free."""
        if int(node_id) not in self._index:
            raise KeyError(f"no node {node_id}")
        (self._fixed.add if fixed else self._fixed.discard)(int(node_id))

    # -- arrays ------------------------------------------------------------------------------------------------
    @property
    def poses(self) -> np.ndarray:
        """All poses (N, d, d) in node order (a copy-free cached view; use set_poses to change them)."""
        if self._poses_cache is None:
            m = self.matrix_size
            self._poses_cache = np.concatenate(self._pose_chunks) if self._pose_chunks else np.zeros((0, m, m))
            self._pose_chunks = [self._poses_cache]
        return self._poses_cache

    def set_poses(self, poses: np.ndarray) -> None:
        """Replace all poses (N, d, d) in node order."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != self.poses.shape:
            raise ValueError(f"poses must have shape {self.poses.shape}, got {poses.shape}")
        self._poses_cache = poses.copy()
        self._pose_chunks = [self._poses_cache]

    def pose(self, node_id: int) -> np.ndarray:
        """Pose of node `node_id` (a copy)."""
        return self.poses[self._index[int(node_id)]].copy()

    @property
    def fixed_mask(self) -> np.ndarray:
        """Boolean (N,) array, True for fixed nodes."""
        mask = np.zeros(self.num_nodes, dtype=bool)
        for nid in self._fixed:
            mask[self._index[nid]] = True
        return mask

    @property
    def fixed_ids(self) -> list[int]:
        """Ids of the fixed nodes in node order."""
        return [nid for nid in self._ids if nid in self._fixed]

    def edges(self) -> EdgeArrays:
        """All edges as arrays with node INDICES (rows of `poses`); raises KeyError for an unknown node id."""
        if self._edges_cache is None:
            m, k = self.matrix_size, self.tangent_dim
            if self._edge_chunks:
                ids_i = np.concatenate([c[0] for c in self._edge_chunks])
                ids_j = np.concatenate([c[1] for c in self._edge_chunks])
                Z = np.concatenate([c[2] for c in self._edge_chunks])
                info = np.concatenate([c[3] for c in self._edge_chunks])
                loop = np.concatenate([c[4] for c in self._edge_chunks])
                self._edge_chunks = [(ids_i, ids_j, Z, info, loop)]
            else:
                ids_i = ids_j = np.zeros(0, dtype=np.int64)
                Z, info, loop = np.zeros((0, m, m)), np.zeros((0, k, k)), np.zeros(0, dtype=bool)
            self._edges_cache = EdgeArrays(self._indices(ids_i), self._indices(ids_j), Z, info, loop)
        return self._edges_cache

    def edge_node_ids(self) -> tuple[np.ndarray, np.ndarray]:
        """Node ids (not indices) of the edge ends, (E,) each."""
        self.edges()
        c = self._edge_chunks[0] if self._edge_chunks else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        return c[0].copy(), c[1].copy()

    def _indices(self, ids: np.ndarray) -> np.ndarray:
        """Node indices of node ids, vectorised through a sorted lookup."""
        if len(ids) == 0:
            return np.zeros(0, dtype=np.int64)
        known = np.asarray(self._ids, dtype=np.int64)
        order = np.argsort(known)
        pos = np.searchsorted(known[order], ids)
        pos = np.clip(pos, 0, len(known) - 1)
        bad = known[order][pos] != ids
        if np.any(bad):
            raise KeyError(f"edge refers to unknown node id {int(ids[bad][0])}")
        return order[pos]

    def copy(self) -> "PoseGraph":
        """A deep copy."""
        g = PoseGraph(self.dim)
        if self.num_nodes:
            g.add_nodes(np.asarray(self._ids), self.poses)
        g._fixed = set(self._fixed)
        if self._edge_chunks:
            self.edges()
            i, j, Z, info, loop = self._edge_chunks[0]
            g.add_edges(i, j, Z, info, kind=loop)
        return g

    def with_poses(self, poses: np.ndarray) -> "PoseGraph":
        """A copy of this graph with the poses (N, d, d) replaced."""
        g = self.copy()
        g.set_poses(poses)
        return g

    def __repr__(self) -> str:
        return f"PoseGraph(SE({self.dim}), {self.num_nodes} nodes, {self.num_edges} edges, {len(self._fixed)} fixed)"
