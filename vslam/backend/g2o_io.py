"""Read and write pose graphs in g2o format (VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX_SE2, EDGE_SE2, FIX); read TORO 2-D.

Information matrices are interpreted exactly as `gtsam.readG2o` does (checked in tests): g2o stores the EDGE_SE3:QUAT
information upper triangle in [translation, rotation] order; we (and GTSAM's Pose3) use [rotation, translation], so
the 6x6 matrix is symmetrically permuted, Ω_ours = P^T Ω_g2o P. EDGE_SE2 stores [x, y, theta], which is already
GTSAM's Pose2 order. TORO's EDGE2 stores the information as I11 I12 I22 I33 I13 I23.
Edges between consecutive ids (|i - j| == 1) are marked odometry, all others loop closures. Nodes that have no
VERTEX line start from the composition of the edges (a breadth-first walk from the nodes that have one).
"""

from __future__ import annotations

from collections import defaultdict, deque
from pathlib import Path

import numpy as np

from vslam.backend.graph import PoseGraph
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


def read_g2o(path: str | Path) -> PoseGraph:
    """Pose graph from a g2o (or TORO 2-D) file; raises VslamError naming the file and line on bad input."""
    path = Path(path)
    if not path.is_file():
        raise VslamError(f"{path}: pose-graph file not found; pass an existing .g2o file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise VslamError(f"{path}: cannot read as text ({exc}); pass a g2o text file") from exc

    dim: int | None = None
    vertices: dict[int, list[float]] = {}
    edge_rows: list[list[float]] = []
    edge_tags: list[str] = []
    fixed: list[tuple[int, int]] = []  # (node id, line number)
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        if tag == "FIX":
            try:
                fixed.extend((int(p), lineno) for p in parts[1:])
            except ValueError:
                raise VslamError(f"{path}:{lineno}: FIX needs integer node ids, got {line.strip()!r}") from None
            continue
        if tag not in _TAGS:
            raise VslamError(
                f"{path}:{lineno}: unsupported g2o element {tag!r}; supported: {', '.join(_TAGS)} and FIX"
            )
        tag_dim, n_fields = _TAGS[tag]
        if dim is None:
            dim = tag_dim
        elif dim != tag_dim:
            raise VslamError(f"{path}:{lineno}: {tag} mixes SE({tag_dim}) into an SE({dim}) graph")
        if len(parts) - 1 != n_fields:
            raise VslamError(f"{path}:{lineno}: {tag} needs {n_fields} numbers, found {len(parts) - 1}")
        try:
            nums = [float(p) for p in parts[1:]]
        except ValueError:
            raise VslamError(f"{path}:{lineno}: {tag} has a non-numeric field in {line.strip()!r}") from None
        if not all(np.isfinite(nums)):
            raise VslamError(f"{path}:{lineno}: {tag} has a non-finite number")
        if tag.startswith("VERTEX"):
            nid = int(nums[0])
            if nid in vertices:
                raise VslamError(f"{path}:{lineno}: vertex {nid} defined twice")
            vertices[nid] = nums[1:]
        else:
            edge_rows.append(nums)
            edge_tags.append(tag)
    if dim is None:
        raise VslamError(f"{path}: no vertices or edges found; is this a g2o pose-graph file?")

    graph = PoseGraph(dim)
    if edge_rows:
        E = np.asarray(edge_rows)
        ei, ej = E[:, 0].astype(np.int64), E[:, 1].astype(np.int64)
        if dim == 3:
            Z = make_pose(quat_to_rotmat(E[:, 5:9]), E[:, 2:5])
            info = _symmetric_from_upper(E[:, 9:30], 6)[:, _PERM_SE3][:, :, _PERM_SE3]
        else:
            Z = make_pose2(E[:, 2], E[:, 3], E[:, 4])
            toro = np.array([t == "EDGE2" for t in edge_tags])
            info = _symmetric_from_upper(E[:, 5:11], 3)
            if np.any(toro):
                T = np.zeros((int(toro.sum()), 3, 3))
                for col, (r, c) in enumerate(_TORO_ENTRIES):
                    T[:, r, c] = T[:, c, r] = E[toro, 5 + col]
                info[toro] = T
    else:
        ei = ej = np.zeros(0, dtype=np.int64)
        Z = np.zeros((0, dim + 1, dim + 1))
        info = np.zeros((0, 3 * (dim - 1), 3 * (dim - 1)))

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
    return graph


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
