"""The back-end's compiled passes (`backend/graph_kernels`) give the numbers of their numpy references.

Oracles: `EdgeBlocks.squared_errors_reference` (errors by the geometry module's Log), `EdgeBlocks.blocks` +
`NormalEquations.assemble_edge_blocks` (the batched numpy blocks, themselves checked against dense J^T Ω J in
test_backend_solver) and `Group.retract` (X @ Exp(d) by the geometry module's maps), on graphs with every branch of
the maps: tiny, medium and near-pi rotations, edges used in both orientations, a self-loop, fixed nodes, weights.
"""

from __future__ import annotations

import numpy as np
import pytest

from vslam.backend.gauss_newton import PoseGraphProblem
from vslam.backend.graph import PoseGraph
from vslam.geometry.se2 import se2_exp
from vslam.geometry.se3 import se3_exp, se3_inverse


def _tangent(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Tangent vectors (n, k) whose rotations are tiny, medium or within 1e-4 rad of pi, one third each."""
    k = 6 if dim == 3 else 3
    xi = rng.normal(size=(n, k))
    rot = slice(0, 3) if dim == 3 else slice(2, 3)
    scale = np.array([1e-7, 0.5, 1.0])[np.arange(n) % 3]
    xi[:, rot] *= scale[:, None]
    near_pi = np.arange(n) % 3 == 2
    norm = np.linalg.norm(xi[near_pi, rot], axis=1, keepdims=True)
    xi[near_pi, rot] *= (np.pi - 1e-4) / norm
    return xi


def _graph(dim: int, seed: int) -> PoseGraph:
    """A chain with random loops (both orientations), a self-loop, random SPD information, two fixed nodes."""
    rng = np.random.default_rng(seed)
    n, loops = 50, 70
    exp = se3_exp if dim == 3 else se2_exp
    poses = exp(_tangent(rng, n, dim) * 3.0)
    i = np.concatenate([np.arange(n - 1), rng.integers(0, n, loops), [7]])
    j = np.concatenate([np.arange(1, n), rng.integers(0, n, loops), [7]])
    inv = se3_inverse if dim == 3 else (lambda T: np.linalg.inv(T))
    Z = inv(poses[i]) @ poses[j] @ exp(_tangent(rng, len(i), dim))  # errors of every size, near pi included
    k = 6 if dim == 3 else 3
    A = rng.normal(size=(len(i), k, k))
    information = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(k)
    graph = PoseGraph(dim=dim)
    graph.add_nodes(np.arange(n), poses)
    graph.add_edges(i, j, Z, information)
    graph.fix(0)
    graph.fix(n // 2)
    return graph


@pytest.mark.parametrize("dim", [3, 2])
def test_compiled_errors_equal_the_numpy_rows(dim: int) -> None:
    problem = PoseGraphProblem(_graph(dim, seed=1))
    problem.system  # noqa: B018 - orients the edges: both orientations in use
    blocks = problem.edge_blocks
    assert 0 < blocks.num_forward < blocks.E
    e, s = blocks.squared_errors(problem.graph.poses)
    e_ref, s_ref = blocks.squared_errors_reference(problem.graph.poses)
    rot = slice(0, 3) if dim == 3 else slice(2, 3)
    assert np.linalg.norm(e_ref[:, rot], axis=1).max() > np.pi - 1e-3  # the near-pi branch is exercised
    np.testing.assert_allclose(e, e_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(s, s_ref, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("weighted", [False, True])
def test_compiled_assembly_equals_the_numpy_blocks(dim: int, weighted: bool) -> None:
    problem = PoseGraphProblem(_graph(dim, seed=2))
    system, blocks = problem.system, problem.edge_blocks
    e, _ = blocks.squared_errors_reference(problem.graph.poses)
    weights = np.random.default_rng(3).uniform(0.0, 2.0, blocks.E) if weighted else None
    omega = blocks.information if weights is None else blocks.information * weights[:, None, None]
    data_ref, grad_ref = (x.copy() for x in system.assemble_edge_blocks(blocks.blocks(e, omega)))
    data, grad = system.assemble_rows(lambda target, out: blocks.add_rows(e, weights, target, out))
    H_ref, H = system.matrix(data_ref).toarray(), system.matrix(data).toarray()
    assert np.abs(H_ref).max() > 0 and np.abs(grad_ref).max() > 0
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-11 * np.abs(H_ref).max())
    np.testing.assert_allclose(grad, grad_ref, rtol=0, atol=1e-11 * np.abs(grad_ref).max())


@pytest.mark.parametrize("dim", [3, 2])
def test_compiled_retraction_equals_pose_times_exp(dim: int) -> None:
    rng = np.random.default_rng(4)
    graph = _graph(dim, seed=5)
    problem = PoseGraphProblem(graph)
    free = problem.system.free_nodes
    step = _tangent(rng, len(free), dim)
    poses = graph.poses.copy()
    got = problem.retract(poses, step)
    expected = poses.copy()
    expected[free] = problem.group.retract(poses[free], step)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(poses, graph.poses)  # the input is left as it was
    fixed = np.setdiff1d(np.arange(graph.num_nodes), free)
    np.testing.assert_array_equal(got[fixed], poses[fixed])
