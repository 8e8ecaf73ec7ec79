"""The two sparse solvers of the normal equations (CHOLMOD, SuperLU) give the same step as a dense solve."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from vslam.backend import linear_system
from vslam.backend.g2o_io import read_g2o
from vslam.backend.gauss_newton import PoseGraphProblem, optimize
from vslam.backend.residuals import between_errors_and_jacobians
from vslam.backend.graph import PoseGraph
from vslam.geometry.se3 import se3_exp, se3_inverse

needs_cholmod = pytest.mark.skipif(linear_system.cholmod is None, reason="scikit-sparse (CHOLMOD) not installed")
SOLVERS = ["superlu", pytest.param("cholmod", marks=needs_cholmod)]


def noisy_graph(num_nodes: int = 60, num_loops: int = 40, seed: int = 0) -> PoseGraph:
    """SE(3) chain with random loops, a duplicated edge, full information matrices and two fixed nodes."""
    rng = np.random.default_rng(seed)
    truth = np.empty((num_nodes, 4, 4))
    truth[0] = np.eye(4)
    steps = se3_exp(np.column_stack([0.1 * rng.standard_normal((num_nodes - 1, 3)),
                                     rng.standard_normal((num_nodes - 1, 3))]))
    for n in range(1, num_nodes):
        truth[n] = truth[n - 1] @ steps[n - 1]
    i = np.concatenate([np.arange(num_nodes - 1), rng.integers(0, num_nodes, num_loops), [3]])
    j = np.concatenate([np.arange(1, num_nodes), rng.integers(0, num_nodes, num_loops), [4]])
    keep = i != j
    i, j = i[keep], j[keep]
    noise = se3_exp(0.02 * rng.standard_normal((len(i), 6)))
    Z = se3_inverse(truth[i]) @ truth[j] @ noise
    A = rng.standard_normal((len(i), 6, 6))
    information = A @ np.swapaxes(A, 1, 2) + 6.0 * np.eye(6)
    graph = PoseGraph(dim=3)
    graph.add_nodes(np.arange(num_nodes), truth @ se3_exp(0.05 * rng.standard_normal((num_nodes, 6))))
    graph.add_edges(i, j, Z, information)
    graph.fix(0)
    graph.fix(num_nodes // 2)
    return graph


def steps_of(problem: PoseGraphProblem, damping: float) -> np.ndarray:
    """The step (free nodes, k) of the problem's normal equations at the graph's poses."""
    data, grad = problem.linearize(problem.graph.poses)
    return problem.system.solve(data, grad, damping)


def assert_system_equals_dense(problem: PoseGraphProblem, data, grad, e, Ji, Jj, omega) -> None:
    """Oracle: the assembled H and g equal dense J^T Ω J and J^T Ω e built from per-edge Jacobians (E, k, k) and
    information (E, k, k), over all nodes, then restricted to the free ones in our coordinate order."""
    E, k, N = len(e), problem.k, problem.graph.num_nodes
    A = np.zeros((E * k, N * k))
    W = np.zeros((E * k, E * k))
    for n, (i, j) in enumerate(zip(problem.i, problem.j)):
        rows = slice(n * k, (n + 1) * k)
        A[rows, i * k:(i + 1) * k] += Ji[n]
        A[rows, j * k:(j + 1) * k] += Jj[n]
        W[rows, rows] = omega[n]
    free = (problem.system.free_nodes[:, None] * k + np.arange(k)).ravel()
    H_dense = (A.T @ W @ A)[np.ix_(free, free)]
    g_dense = (A.T @ W @ e.ravel())[free]
    order = problem.system._node_pos.ravel()  # our position of each free node's coordinates
    H = problem.system.matrix(data).toarray()[np.ix_(order, order)]
    assert np.allclose(H, H_dense, rtol=1e-10, atol=1e-8 * np.abs(H_dense).max())
    assert np.allclose(grad[order], g_dense, rtol=1e-10, atol=1e-8 * np.abs(g_dense).max())


@pytest.mark.parametrize("solver", SOLVERS)
def test_assembled_system_equals_dense_jacobian_products(solver: str) -> None:
    graph = noisy_graph()
    graph.add_edge(5, 5, se3_exp(np.full(6, 0.01)), np.eye(6))  # a self-loop: constant error, no curvature
    problem = PoseGraphProblem(graph, linear_solver=solver)
    data, grad = problem.linearize(graph.poses)
    e, Ji, Jj = between_errors_and_jacobians(problem.group, graph.poses, problem.i, problem.j, problem.Z_inv)
    assert_system_equals_dense(problem, data, grad, e, Ji, Jj, problem.information)


@pytest.mark.parametrize("solver", SOLVERS)
def test_reordered_edges_keep_errors_kernels_and_weights_in_given_order(solver: str) -> None:
    # The assembly reorders and reverses edges internally (`NormalEquations.edge_order`, `EdgeBlocks.orient`);
    # errors, kernels by edge kind and GNC edge weights must still refer to the edges as given. Oracle: dense
    # J^T W Ω J and J^T W Ω e with W = IRLS weight x edge weight per edge, all in the given order.
    from vslam.backend.kernels import edge_losses_and_weights

    graph = noisy_graph(num_nodes=40, num_loops=60, seed=3)
    e_all = graph.edges()
    is_loop = np.zeros(len(e_all.i), dtype=bool)
    is_loop[39:] = True  # the chain first, then the random loops
    g2 = PoseGraph(dim=3)
    g2.add_nodes(np.arange(40), graph.poses)
    g2.add_edges(e_all.i, e_all.j, e_all.measurements, e_all.information, np.where(is_loop, "loop", "odometry"))
    g2.fix(0)
    problem = PoseGraphProblem(g2, kernel={"odometry": None, "loop": "cauchy"}, linear_solver=solver)
    flipped = problem.system.flipped
    assert flipped.any() and not flipped.all()  # the test needs both orientations
    rng = np.random.default_rng(4)
    weights = rng.uniform(0.1, 1.0, len(problem.i))
    e, Ji, Jj = between_errors_and_jacobians(problem.group, g2.poses, problem.i, problem.j, problem.Z_inv)
    s = np.einsum("ea,eab,eb->e", e, problem.information, e)
    got_e, got_s = problem.squared_errors(g2.poses)
    np.testing.assert_allclose(got_e, e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_s, s, rtol=1e-12, atol=0)
    loss, irls = edge_losses_and_weights(s, problem.is_loop, problem.kernels)
    assert problem.cost(g2.poses, weights) == pytest.approx(float(np.sum(weights * loss)), rel=1e-12)
    data, grad = problem.linearize(g2.poses, weights)
    omega = (weights * irls)[:, None, None] * problem.information
    assert_system_equals_dense(problem, data, grad, e, Ji, Jj, omega)
    # The shared work arrays (relative poses / linearisation) leave the next cost exact.
    assert problem.cost(g2.poses, weights) == pytest.approx(float(np.sum(weights * loss)), rel=1e-12)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("damping", [0.0, 1e-3])
def test_solver_matches_a_dense_solve(solver: str, damping: float) -> None:
    graph = noisy_graph()
    problem = PoseGraphProblem(graph, linear_solver=solver)
    assert problem.system.linear_solver == solver
    data, grad = problem.linearize(graph.poses)
    H = problem.system.matrix(data).toarray()
    H[np.diag_indices_from(H)] += damping * np.diag(H)
    dense = np.linalg.solve(H, -grad)[problem.system._node_pos]
    scale = np.abs(dense).max()
    assert scale > 1e-3  # a real step, not a converged graph
    assert np.abs(steps_of(problem, damping) - dense).max() <= 1e-9 * scale


@needs_cholmod
@pytest.mark.parametrize("name", ["smallGrid3D", "intel"])
def test_both_solvers_same_step_on_benchmarks(name: str) -> None:
    graph = read_g2o(data_path("posegraphs", f"{name}.g2o"))
    graph.fix(graph.node_ids[0])
    d_lu = steps_of(PoseGraphProblem(graph, linear_solver="superlu"), 0.0)
    d_ch = steps_of(PoseGraphProblem(graph, linear_solver="cholmod"), 0.0)
    assert np.abs(d_ch - d_lu).max() <= 1e-9 * np.abs(d_lu).max()


@pytest.mark.parametrize("solver", SOLVERS)
def test_solver_reaches_gtsam_optimum(solver: str) -> None:
    # smallGrid3D GTSAM Gauss-Newton optimum 517.925335 (../shared/data/README.md).
    graph = read_g2o(data_path("posegraphs", "smallGrid3D.g2o"))
    graph.fix(graph.node_ids[0])
    result = optimize(graph, problem=PoseGraphProblem(graph, linear_solver=solver))
    assert result.converged
    assert abs(result.final_cost - 517.925335) <= 1e-6 * 517.925335


@pytest.mark.parametrize("solver", SOLVERS)
def test_unconstrained_node_raises_linalg_error(solver: str) -> None:
    graph = noisy_graph(num_nodes=10, num_loops=0)
    graph.add_node(99, np.eye(4))  # no edge touches it: a zero block in H
    with pytest.raises(np.linalg.LinAlgError):
        steps_of(PoseGraphProblem(graph, linear_solver=solver), 0.0)


@needs_cholmod
def test_auto_prefers_cholmod_and_falls_back_to_superlu(monkeypatch: pytest.MonkeyPatch) -> None:
    graph = noisy_graph(num_nodes=10, num_loops=3)
    assert PoseGraphProblem(graph).system.linear_solver == "cholmod"
    monkeypatch.setattr(linear_system, "cholmod", None)  # as on a machine without scikit-sparse
    assert PoseGraphProblem(graph).system.linear_solver == "superlu"
    with pytest.raises(ImportError, match="scikit-sparse"):
        PoseGraphProblem(graph, linear_solver="cholmod")
    with pytest.raises(ValueError, match="linear_solver"):
        PoseGraphProblem(graph, linear_solver="qr")


def _block_graph_lower(num_blocks: int, a: np.ndarray, b: np.ndarray, order: np.ndarray):
    """Lower triangle of the permuted block graph matrix (diagonally dominant), for CHOLMOD's factor counts."""
    import scipy.sparse as sp

    new = np.empty(num_blocks, dtype=np.int64)
    new[order] = np.arange(num_blocks)
    lo, hi = np.minimum(new[a], new[b]), np.maximum(new[a], new[b])
    d = np.arange(num_blocks)
    return sp.csc_matrix(
        (np.concatenate([np.ones(len(lo)), np.full(num_blocks, 4.0 * len(lo) + 1.0)]),
         (np.concatenate([hi, d]), np.concatenate([lo, d]))), shape=(num_blocks, num_blocks))


@needs_cholmod
def test_block_ordering_reduces_the_scalar_factors_fill() -> None:
    # A 20 x 20 grid of nodes numbered at random: the natural order fills the factor, AMD on the block graph must
    # not. Oracle: the sum of squared column counts (flops) of CHOLMOD's simplicial factor of the scalar matrix of
    # 6 x 6 blocks, in each order.
    import scipy.sparse as sp

    rng = np.random.default_rng(4)
    side, k = 20, 6
    M = side * side
    grid = np.arange(M).reshape(side, side)
    a = np.concatenate([grid[:, :-1].ravel(), grid[:-1, :].ravel()])
    b = np.concatenate([grid[:, 1:].ravel(), grid[1:, :].ravel()])
    label = rng.permutation(M)
    a, b = label[a], label[b]

    def scalar_flops(order: np.ndarray) -> float:
        L = sp.kron(_block_graph_lower(M, a, b, order), np.ones((k, k)), format="csc")
        L = sp.tril(L + sp.identity(M * k) * (k * 4.0 * len(a)), format="csc")
        factor = linear_system.cholmod.analyze(L, mode="simplicial", ordering_method="natural")
        factor.cholesky_inplace(L)
        counts = np.diff(factor.L().indptr).astype(np.float64)
        return float(np.sum(counts * counts))

    chosen = linear_system.block_ordering_for_cholmod(M, a, b)
    assert np.array_equal(np.sort(chosen), np.arange(M))
    assert scalar_flops(chosen) < 0.2 * scalar_flops(np.arange(M))


@pytest.mark.parametrize("solver", SOLVERS)
def test_reoriented_edges_keep_errors_and_costs(solver: str) -> None:
    # The assembly uses some edges reversed (j, i, Z^-1) with transformed information; the errors the problem
    # reports and the squared whitened errors must still be those of the edges as given.
    from vslam.backend.residuals import between_errors

    graph = noisy_graph()
    problem = PoseGraphProblem(graph, linear_solver=solver)
    assert problem.system.flipped.any()  # building the system reorients edges
    e, s = problem.squared_errors(graph.poses)
    e_ref = between_errors(problem.group, graph.poses, problem.i, problem.j, problem.Z_inv)
    np.testing.assert_allclose(e, e_ref, rtol=0, atol=1e-12)
    s_ref = np.einsum("ea,eab,eb->e", e_ref, problem.information, e_ref)
    np.testing.assert_allclose(s, s_ref, rtol=1e-12)


def test_graph_with_every_node_fixed_has_nothing_to_optimise() -> None:
    graph = noisy_graph(num_nodes=5, num_loops=2)
    for nid in graph.node_ids:
        graph.fix(nid)
    result = optimize(graph)
    assert result.converged and result.iterations == 0
    np.testing.assert_array_equal(result.poses, graph.poses)


@pytest.mark.parametrize("dim", [3, 2])
def test_chunked_linearisation_equals_one_chunk(dim: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from vslam.backend import edge_blocks

    if dim == 3:
        graph = noisy_graph()
    else:
        graph = read_g2o(data_path("posegraphs", "intel.g2o"))
        graph.fix(graph.node_ids[0])
    data, grad = PoseGraphProblem(graph).linearize(graph.poses)
    monkeypatch.setattr(edge_blocks, "CHUNK_EDGES", 7)  # many chunks, the last one partial
    data_c, grad_c = PoseGraphProblem(graph).linearize(graph.poses)
    np.testing.assert_allclose(data_c, data, rtol=1e-11, atol=1e-12 * np.abs(data).max())
    np.testing.assert_allclose(grad_c, grad, rtol=1e-11, atol=1e-12 * np.abs(grad).max())


@needs_cholmod
def test_cholmod_calls_run_openmp_serially_and_restore_the_setting() -> None:
    # CHOLMOD's compiled-in num_threads(4) regions are made inactive only around its calls (`_serial_openmp`).
    gomp = linear_system._GOMP
    if gomp is None:
        pytest.skip("CHOLMOD here does not use GNU OpenMP")
    before = gomp.omp_get_max_active_levels()
    with linear_system._serial_openmp():
        assert gomp.omp_get_max_active_levels() == 0
    assert gomp.omp_get_max_active_levels() == before
    graph = noisy_graph(num_nodes=12, num_loops=4)
    steps_of(PoseGraphProblem(graph, linear_solver="cholmod"), 0.0)
    assert gomp.omp_get_max_active_levels() == before
