"""Read and write pose graphs in g2o format (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX_SE2, EDGE_SE2, FIX); read TORO 2-D.

Information matrices are interpreted exactly as `gtsam.readG2o` does (checked in tests): g2o stores the EDGE_SE3:QUAT
information upper triangle in [translation, rotation] order; we (and GTSAM's Pose3) use [rotation, translation], so
the 6x6 matrix is symmetrically permuted, Ω_ours = P^T Ω_g2o P. EDGE_SE2 stores [x, y, theta], which is already
GTSAM's Pose2 order. TORO's EDGE2 stores the information as I11 I12 I22 I33 I13 I23.
Edges between consecutive ids (|i - j| == 1) are marked odometry, all others loop closures. A file without any
VERTEX line starts from the composition of its edges (a breadth-first walk from the smallest id, as
gtsam.readG2o); in a file with VERTEX lines, an edge to an undefined vertex is an error.
Every edge is validated on reading (`read_g2o_checked`: what is refused, what is repaired with a warning).
"""

from __future__ import annotations

import warnings
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.backend.graph import PoseGraph
from vslam.backend.information import REPAIR_FLOOR, check_information, project_to_positive_definite
from vslam.errors import VslamError
from vslam.geometry.se2 import make_pose2, pose2_to_xytheta
from vslam.geometry.se3 import make_pose
from vslam.geometry.so3 import quat_to_rotmat, rotmat_to_quat

# g2o [t, r] order -> ours [r, t].
_PERM_SE3 = np.array([3, 4, 5, 0, 1, 2])
_TRIU6 = np.triu_indices(6)
_TRIU3 = np.triu_indices(3)
# TORO EDGE2 information order I11 I12 I22 I33 I13 I23 as (row, col) of the 3x3 [x, y, theta] matrix.
_TORO_ENTRIES = ((0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2))

# tag -> (dimension, number of numeric fields after the tag)
_TAGS = {
    "VERTEX_SE3:QUAT": (3, 8),
    "EDGE_SE3:QUAT": (3, 2 + 7 + 21),
    "VERTEX_SE2": (2, 4),
    "EDGE_SE2": (2, 2 + 3 + 6),
    "VERTEX2": (2, 4),
    "EDGE2": (2, 2 + 3 + 6),
}


def _symmetric_from_upper(values: np.ndarray, n: int) -> np.ndarray:
    """Symmetric matrices (E, n, n) from row-major upper triangles (E, n(n+1)/2)."""
    iu = _TRIU6 if n == 6 else _TRIU3
    M = np.zeros((len(values), n, n))
    M[:, iu[0], iu[1]] = values
    M[:, iu[1], iu[0]] = values
    return M


class GraphWarning(UserWarning):
    """A pose-graph file was read with a repair (information matrices, anchors) or a dropped line."""


@dataclass
class ReadReport:
    """What reading a pose-graph file repaired or dropped, with line numbers (1-based) and one message each."""

    path: str
    repaired_edges: list[int] = field(default_factory=list)  # edge indices (rows of graph.edges())
    repaired_lines: list[int] = field(default_factory=list)
    self_loop_lines: list[int] = field(default_factory=list)  # dropped
    anchored_nodes: list[int] = field(default_factory=list)  # first node of each piece, fixed
    num_pieces: int = 1
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-ready: repaired edge indices and lines, dropped self-loop lines, anchored nodes, warnings."""
        return {
            "repaired_edges": list(self.repaired_edges), "repaired_lines": list(self.repaired_lines),
            "dropped_self_loop_lines": list(self.self_loop_lines), "pieces": self.num_pieces,
            "anchored_nodes": list(self.anchored_nodes), "warnings": list(self.warnings),
        }


def read_g2o(path: str | Path, strict: bool = False) -> PoseGraph:
    """Pose graph from a g2o (or TORO 2-D) file, validated (`read_g2o_checked`); each repair is a GraphWarning."""
    graph, report = read_g2o_checked(path, strict=strict)
    for message in report.warnings:
        warnings.warn(message, GraphWarning, stacklevel=2)
    return graph


def _lines_text(lines: list[int]) -> str:
    """'12, 40, 41' or '12, 40, 41, 57, 90, ...': the first five line numbers."""
    return ", ".join(map(str, lines[:5])) + (", ..." if len(lines) > 5 else "")


def read_g2o_checked(path: str | Path, strict: bool = False) -> tuple[PoseGraph, ReadReport]:
    """Pose graph from a g2o (or TORO 2-D) file and what reading it repaired; raises VslamError naming the file
    and line on bad input.

    Refused (VslamError): unsupported tags, wrong field counts, non-numeric, non-integer ids, NaN/inf, a zero
    quaternion, duplicate vertex ids, an edge to a vertex that no VERTEX line defines (in a file that has VERTEX
    lines), an information matrix without a positive eigenvalue, FIX of an unknown node, an empty file.
    Repaired, with a warning in the report (refused too when strict): information matrices that are not positive
    definite (eigenvalue projection, `vslam.backend.information`), self-loop edges (dropped: they constrain
    nothing), a graph in pieces (each piece without a FIX line gets its first node fixed).
    """
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: pose-graph file not found; pass an existing .g2o file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise VslamError(f"{path}: cannot read as text ({exc}); pass a g2o text file") from exc
    report = ReadReport(str(path))

    dim: int | None = None
    vertices: dict[int, list[float]] = {}
    vertex_lines: dict[int, int] = {}
    edge_rows: list[list[float]] = []
    edge_ids: list[tuple[int, int]] = []
    edge_tags: list[str] = []
    edge_lines: list[int] = []
    fixed: list[tuple[int, int]] = []  # (node id, line number)
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        if tag == "FIX":
            fixed.extend((_node_id(path, lineno, tag, p), lineno) for p in parts[1:])
            continue
        if tag not in _TAGS:
            raise VslamError(
                f"{path}:{lineno}: unsupported g2o element {tag[:40]!r}; supported: {', '.join(_TAGS)} and FIX"
            )
        tag_dim, n_fields = _TAGS[tag]
        if dim is None:
            dim = tag_dim
        elif dim != tag_dim:
            raise VslamError(f"{path}:{lineno}: {tag} mixes SE({tag_dim}) into an SE({dim}) graph")
        if len(parts) - 1 != n_fields:
            raise VslamError(f"{path}:{lineno}: {tag} needs {n_fields} numbers, found {len(parts) - 1}")
        n_ids = 1 if tag.startswith("VERTEX") else 2
        ids = [_node_id(path, lineno, tag, p) for p in parts[1: 1 + n_ids]]
        try:
            nums = [float(p) for p in parts[1 + n_ids:]]
        except ValueError:
            raise VslamError(f"{path}:{lineno}: {tag} has a non-numeric field in {line.strip()[:80]!r}") from None
        if not all(np.isfinite(nums)):
            raise VslamError(f"{path}:{lineno}: {tag} has a non-finite number (nan or inf); fix or remove the line")
        if tag_dim == 3:
            q_scale = max(abs(v) for v in nums[3:7])
            if not q_scale > 1e-12:
                raise VslamError(f"{path}:{lineno}: {tag} has a zero quaternion; a rotation needs a non-zero one")
            nums[3:7] = [v / q_scale for v in nums[3:7]]  # its norm can then not overflow
        if n_ids == 1:
            nid = ids[0]
            if nid in vertices:
                raise VslamError(
                    f"{path}:{lineno}: vertex {nid} defined twice (first at line {vertex_lines[nid]}); remove one"
                )
            vertices[nid] = nums
            vertex_lines[nid] = lineno
        elif ids[0] == ids[1]:
            report.self_loop_lines.append(lineno)
        else:
            edge_rows.append(nums)
            edge_ids.append((ids[0], ids[1]))
            edge_tags.append(tag)
            edge_lines.append(lineno)
    if dim is None:
        raise VslamError(f"{path}: no vertices or edges found; is this a g2o pose-graph file?")
    if vertices:
        for (a, b), lineno in zip(edge_ids, edge_lines):
            for nid in (a, b):
                if nid not in vertices:
                    raise VslamError(
                        f"{path}:{lineno}: edge {a} -> {b} refers to vertex {nid}, which no VERTEX line defines; "
                        "add the vertex or remove the edge"
                    )
    if report.self_loop_lines:
        report.warnings.append(
            f"{path}: {len(report.self_loop_lines)} self-loop edge(s) (a vertex to itself, lines "
            f"{_lines_text(report.self_loop_lines)}) constrain nothing and were dropped"
        )

    graph = PoseGraph(dim)
    k = 3 * (dim - 1)
    if edge_rows:
        E = np.asarray(edge_rows)
        ei = np.asarray([a for a, _ in edge_ids], dtype=np.int64)
        ej = np.asarray([b for _, b in edge_ids], dtype=np.int64)
        if dim == 3:
            Z = make_pose(quat_to_rotmat(E[:, 3:7]), E[:, 0:3])
            info = _symmetric_from_upper(E[:, 7:28], 6)[:, _PERM_SE3][:, :, _PERM_SE3]
        else:
            Z = make_pose2(E[:, 0], E[:, 1], E[:, 2])
            toro = np.array([t == "EDGE2" for t in edge_tags])
            info = _symmetric_from_upper(E[:, 3:9], 3)
            if np.any(toro):
                T = np.zeros((int(toro.sum()), 3, 3))
                for col, (r, c) in enumerate(_TORO_ENTRIES):
                    T[:, r, c] = T[:, c, r] = E[toro, 3 + col]
                info[toro] = T
        info = _validated_information(path, info, edge_lines, strict, report)
    else:
        ei = ej = np.zeros(0, dtype=np.int64)
        Z = np.zeros((0, dim + 1, dim + 1))
        info = np.zeros((0, k, k))

    poses = _vertex_poses(vertices, dim)
    poses = _complete_by_composition(path, poses, ei, ej, Z, dim)
    ids = np.array(sorted(poses), dtype=np.int64)
    graph.add_nodes(ids, np.stack([poses[i] for i in ids.tolist()]))
    for nid, lineno in fixed:
        if not graph.has_node(nid):
            raise VslamError(f"{path}:{lineno}: FIX refers to unknown node {nid}")
        graph.fix(nid)
    if len(ei):
        graph.add_edges(ei, ej, Z, info, kind=np.abs(ei - ej) != 1)
    _anchor_pieces(path, graph, report)
    if strict and report.warnings:
        raise VslamError(report.warnings[0] + " (strict reading refuses this; drop --strict to accept the repair)")
    return graph, report


def _node_id(path: Path, lineno: int, tag: str, token: str) -> int:
    """A node id token as an int (64-bit), or VslamError naming the line."""
    try:
        nid = int(token)
    except ValueError:
        raise VslamError(f"{path}:{lineno}: {tag} needs integer node ids, got {token[:40]!r}") from None
    if not -(2**63) <= nid < 2**63:
        raise VslamError(f"{path}:{lineno}: {tag} node id {token[:40]} does not fit in 64 bits")
    return nid


def _validated_information(
    path: Path, info: np.ndarray, lines: list[int], strict: bool, report: ReadReport
) -> np.ndarray:
    """Information matrices (E, k, k) checked (finite, symmetric, PD); the not-PD ones repaired in a copy."""
    check = check_information(info)
    if check.unrepairable.any():
        n = int(np.flatnonzero(check.unrepairable)[0])
        raise VslamError(
            f"{path}:{lines[n]}: the edge's information matrix has no positive eigenvalue (all zero or negative); "
            "give it a positive definite information matrix or remove the edge"
        )
    bad = np.flatnonzero(check.not_positive_definite)
    if len(bad) == 0:
        return info
    report.repaired_edges = bad.tolist()
    report.repaired_lines = [lines[n] for n in bad.tolist()]
    report.warnings.append(
        f"{path}: {len(bad)} of {len(info)} edges have an information matrix that is not positive definite "
        f"(lines {_lines_text(report.repaired_lines)}); repaired by flooring their eigenvalues at "
        f"{REPAIR_FLOOR:g} of the largest"
    )
    info = info.copy()
    info[bad] = project_to_positive_definite(info[bad])
    return info


def _anchor_pieces(path: Path, graph: PoseGraph, report: ReadReport) -> None:
    """Fix the first node of every connected piece of `graph` without a fixed node, when it has several pieces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    N = graph.num_nodes
    e = graph.edges()
    num, label = connected_components(coo_matrix((np.ones(len(e)), (e.i, e.j)), shape=(N, N)), directed=False)
    report.num_pieces = int(num)
    if num <= 1:
        return
    has_fixed = np.zeros(num, dtype=bool)
    has_fixed[label[graph.fixed_mask]] = True
    _, first = np.unique(label, return_index=True)  # first node (in node order) of each piece
    ids = graph.node_ids
    anchors = [ids[n] for n in first[~has_fixed].tolist()]
    for nid in anchors:
        graph.fix(nid)
    report.anchored_nodes = anchors
    named = ", ".join(map(str, anchors[:5])) + (", ..." if len(anchors) > 5 else "")
    report.warnings.append(
        f"{path}: the graph is in {num} pieces that no edge connects; each piece without a FIX line has its "
        f"first node fixed ({len(anchors)} node(s): {named})"
    )


def _vertex_poses(vertices: dict[int, list[float]], dim: int) -> dict[int, np.ndarray]:
    """Pose matrices of the VERTEX lines, keyed by node id."""
    if not vertices:
        return {}
    ids = list(vertices)
    V = np.asarray([vertices[i] for i in ids])
    if dim == 3:
        T = make_pose(quat_to_rotmat(V[:, 3:7]), V[:, 0:3])
    else:
        T = make_pose2(V[:, 0], V[:, 1], V[:, 2])
    return dict(zip(ids, T))


def _complete_by_composition(
    path: Path, poses: dict[int, np.ndarray], ei: np.ndarray, ej: np.ndarray, Z: np.ndarray, dim: int
) -> dict[int, np.ndarray]:
    """Poses for nodes without a VERTEX line, by composing edges breadth-first from the known nodes."""
    referenced = set(ei.tolist()) | set(ej.tolist())
    missing = referenced - set(poses)
    if not missing:
        return poses
    poses = dict(poses)
    if not poses:
        # No vertex at all: the smallest id is the origin, like gtsam.readG2o.
        poses[min(referenced)] = np.eye(dim + 1)
    # Odometry edges (consecutive ids) first, as gtsam.readG2o composes them; then any edge for the rest.
    odometry = np.abs(ei - ej) == 1
    for allowed in (odometry, np.ones_like(odometry)):
        adjacency: dict[int, list[tuple[int, int, bool]]] = defaultdict(list)
        for k in np.flatnonzero(allowed).tolist():
            a, b = int(ei[k]), int(ej[k])
            adjacency[a].append((b, k, True))
            adjacency[b].append((a, k, False))
        queue = deque(sorted(poses))
        while queue:
            a = queue.popleft()
            for b, k, forward in adjacency[a]:
                if b in poses:
                    continue
                poses[b] = poses[a] @ (Z[k] if forward else np.linalg.inv(Z[k]))
                queue.append(b)
    unreached = referenced - set(poses)
    if unreached:
        raise VslamError(
            f"{path}: nodes {sorted(unreached)[:5]} have no VERTEX line and no edge path to a node that has one"
        )
    return poses


def write_g2o(path: str | Path, graph: PoseGraph) -> None:
    """Write a pose graph as g2o (VERTEX/EDGE/FIX lines, information back in g2o order), full float precision."""
    path = Path(path)
    lines: list[str] = []
    ids = graph.node_ids
    poses = graph.poses
    fmt = "{:.17g}".format
    if graph.dim == 3:
        q = rotmat_to_quat(poses[:, :3, :3])
        t = poses[:, :3, 3]
        for nid, tt, qq in zip(ids, t, q):
            lines.append("VERTEX_SE3:QUAT " + str(nid) + " " + " ".join(map(fmt, np.concatenate([tt, qq]))))
    else:
        xyt = pose2_to_xytheta(poses)
        for nid, v in zip(ids, xyt):
            lines.append("VERTEX_SE2 " + str(nid) + " " + " ".join(map(fmt, v)))
    e = graph.edges()
    id_i, id_j = graph.edge_node_ids()
    if graph.dim == 3:
        inv_perm = np.argsort(_PERM_SE3)
        info = e.information[:, inv_perm][:, :, inv_perm][:, _TRIU6[0], _TRIU6[1]]
        meas = np.concatenate([e.measurements[:, :3, 3], rotmat_to_quat(e.measurements[:, :3, :3])], axis=1)
        tag = "EDGE_SE3:QUAT"
    else:
        info = e.information[:, _TRIU3[0], _TRIU3[1]]
        meas = pose2_to_xytheta(e.measurements)
        tag = "EDGE_SE2"
    for a, b, m, inf in zip(id_i.tolist(), id_j.tolist(), meas, info):
        lines.append(f"{tag} {a} {b} " + " ".join(map(fmt, m)) + " " + " ".join(map(fmt, inf)))
    fixed = graph.fixed_ids
    if fixed:
        lines.append("FIX " + " ".join(map(str, fixed)))
    try:
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise VslamError(f"{path}: cannot write the pose graph ({exc}); check the output folder") from exc
