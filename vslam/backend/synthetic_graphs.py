"""Generated pose graphs for tests and benchmarks: a 2-D Manhattan world (like Olson's M3500), a 3-D office-like
grid with nearly singular information matrices printed with few digits (like the public 3-D graphs whose files
hold indefinite matrices), and random false loop closures.

Every generator is seeded; the same arguments give the same graph. Initial poses are the odometry composition
(as the public files' VERTEX lines are), measurements are the true relative poses times Exp(noise) with the noise
the edge's information describes.
"""

from __future__ import annotations

import numpy as np

from vslam.backend.graph import PoseGraph
from vslam.geometry.se2 import make_pose2, se2_exp, se2_inverse
from vslam.geometry.se3 import se3_exp, se3_inverse


def _sample_noise(rng: np.random.Generator, information: np.ndarray) -> np.ndarray:
    """Tangent noise (E, k) drawn from N(0, Ω^-1) for information matrices (E, k, k)."""
    cov = np.linalg.inv(information)
    L = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    return (L @ rng.standard_normal(information.shape[:2])[:, :, None])[:, :, 0]


def manhattan_world(
    num_poses: int, seed: int = 0, size: int = 30, sigma_xy: float = 0.05, sigma_theta: float = 0.01,
    loop_probability: float = 0.5,
) -> PoseGraph:
    """2-D Manhattan world: a robot on a unit grid (size x size cells, m) turning at random at intersections,
    odometry between consecutive poses and loop closures to earlier visits of the same grid point."""
    rng = np.random.default_rng(seed)
    xy = np.zeros((num_poses, 2), dtype=np.int64)
    heading = np.zeros(num_poses, dtype=np.int64)  # 0..3 = 0, 90, 180, 270 degrees
    steps = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    for n in range(1, num_poses):
        h = heading[n - 1]
        turn = rng.choice([0, 1, -1], p=[0.6, 0.2, 0.2])
        for candidate in (h + turn, h, h + 1, h - 1, h + 2):
            c = candidate % 4
            nxt = xy[n - 1] + steps[c]
            if 0 <= nxt[0] < size and 0 <= nxt[1] < size:
                break
        heading[n], xy[n] = c, nxt
    truth = make_pose2(xy[:, 0].astype(float), xy[:, 1].astype(float), heading * (np.pi / 2))
    # Loop closures: to the latest earlier visit of the same grid point (not the previous pose), with a probability.
    last_visit: dict[tuple[int, int], int] = {}
    loops_i, loops_j = [], []
    for n in range(num_poses):
        key = (int(xy[n, 0]), int(xy[n, 1]))
        prev = last_visit.get(key)
        if prev is not None and n - prev > 1 and rng.random() < loop_probability:
            loops_i.append(prev)
            loops_j.append(n)
        last_visit[key] = n
    i = np.concatenate([np.arange(num_poses - 1), np.asarray(loops_i, dtype=np.int64)])
    j = np.concatenate([np.arange(1, num_poses), np.asarray(loops_j, dtype=np.int64)])
    information = np.repeat(np.diag([sigma_xy**-2, sigma_xy**-2, sigma_theta**-2])[None], len(i), axis=0)
    Z = se2_inverse(truth[i]) @ truth[j] @ se2_exp(_sample_noise(rng, information))
    return _graph_from_edges(2, num_poses, i, j, Z, information)


def office_grid_3d(
    num_poses: int, seed: int = 0, size: int = 12, digits: int = 6, loops_per_visit: int = 3
) -> PoseGraph:
    """3-D graph like an office survey: a walk on a size^3 grid (m) with loop closures to the latest
    `loops_per_visit` earlier visits of the same point, each
    information matrix nearly singular along one random direction (the 6th eigenvalue 0) and then rounded to
    `digits` significant digits, as a text file would store it: about a third end up indefinite."""
    rng = np.random.default_rng(seed)
    xyz = np.zeros((num_poses, 3), dtype=np.int64)
    moves = np.vstack([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)])
    for n in range(1, num_poses):
        for _ in range(12):
            nxt = xyz[n - 1] + moves[rng.integers(0, 6)]
            if np.all((nxt >= 0) & (nxt < size)):
                break
        xyz[n] = nxt
    R = se3_exp(np.column_stack([0.3 * rng.standard_normal((num_poses, 3)), np.zeros((num_poses, 3))]))
    truth = R.copy()
    truth[:, :3, 3] = xyz
    visits: dict[tuple[int, int, int], list[int]] = {}
    loops_i, loops_j = [], []
    for n in range(num_poses):
        earlier = visits.setdefault(tuple(int(v) for v in xyz[n]), [])
        for prev in earlier[-loops_per_visit:]:
            if n - prev > 1:
                loops_i.append(prev)
                loops_j.append(n)
        earlier.append(n)
    i = np.concatenate([np.arange(num_poses - 1), np.asarray(loops_i, dtype=np.int64)])
    j = np.concatenate([np.arange(1, num_poses), np.asarray(loops_j, dtype=np.int64)])
    E = len(i)
    # Eigenvalues: rotation-like (1e4) and translation-like (1e2) scales, the smallest exactly 0, random axes.
    eig = np.column_stack([rng.uniform(0.5, 2.0, (E, 3)) * 1e4, rng.uniform(0.5, 2.0, (E, 2)) * 1e2, np.zeros(E)])
    Q, _ = np.linalg.qr(rng.standard_normal((E, 6, 6)))
    singular = (Q * eig[:, None, :]) @ np.swapaxes(Q, 1, 2)
    # The noise the measurements carry is well posed (the 6th eigenvalue at the translation scale): the matrix
    # stored claims ignorance in a direction the measurement actually has, as an exported marginal can.
    eig_noise = eig.copy()
    eig_noise[:, 5] = 1e2
    noise_info = (Q * eig_noise[:, None, :]) @ np.swapaxes(Q, 1, 2)
    Z = se3_inverse(truth[i]) @ truth[j] @ se3_exp(_sample_noise(rng, noise_info))
    information = _round_significant(singular, digits)
    information = 0.5 * (information + np.swapaxes(information, 1, 2))
    return _graph_from_edges(3, num_poses, i, j, Z, information)


def _round_significant(x: np.ndarray, digits: int) -> np.ndarray:
    """x rounded to `digits` significant digits, element-wise (as '%.{digits}g' would print it)."""
    with np.errstate(divide="ignore"):
        scale = 10.0 ** (digits - 1 - np.floor(np.log10(np.abs(np.where(x == 0, 1.0, x)))))
    return np.round(x * scale) / scale


def _graph_from_edges(
    dim: int, num_poses: int, i: np.ndarray, j: np.ndarray, Z: np.ndarray, information: np.ndarray
) -> PoseGraph:
    """Graph with poses from the odometry composition (edges k -> k+1 first) and all edges; node 0 fixed."""
    poses = np.empty((num_poses, dim + 1, dim + 1))
    poses[0] = np.eye(dim + 1)
    for n in range(1, num_poses):
        poses[n] = poses[n - 1] @ Z[n - 1]
    graph = PoseGraph(dim)
    graph.add_nodes(np.arange(num_poses), poses)
    graph.add_edges(i, j, Z, information, kind=np.abs(i - j) != 1)
    graph.fix(0)
    return graph


def with_false_loops(graph: PoseGraph, n: int, seed: int, span: float = 10.0) -> PoseGraph:
    """A copy of a 2-D graph plus n false loop closures: uniform random node pairs (never the same node, never
    consecutive), random relative poses (±span m, ±pi), the information of the first edge; appended last."""
    if graph.dim != 2:
        raise ValueError("with_false_loops makes SE(2) loops; the graph is SE(3)")
    rng = np.random.default_rng(seed)
    ids = np.asarray(graph.node_ids)
    a = rng.integers(0, len(ids), n)
    b = (a + rng.integers(2, len(ids) - 1, n)) % len(ids)
    Z = make_pose2(rng.uniform(-span, span, n), rng.uniform(-span, span, n), rng.uniform(-np.pi, np.pi, n))
    out = graph.copy()
    out.add_edges(ids[a], ids[b], Z, np.repeat(graph.edges().information[:1], n, axis=0), kind="loop")
    return out
