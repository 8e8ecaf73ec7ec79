"""Gauss-Newton on pose graphs with IRLS robust kernels and Levenberg-Marquardt damping as the fallback.

Cost (GTSAM's convention): F(X) = Σ_ij w_ij loss(e_ij^T Ω_ij e_ij), loss(s) = s/2 without a kernel, with
e_ij = Log(Z_ij^-1 X_i^-1 X_j). Each iteration linearises all edges at once (analytic Jacobians and per-edge blocks
into reused buffers, `edge_blocks`), assembles the sparse normal equations (`linear_system`), solves them, and
updates on the manifold X ⊞ d = X Exp(d). The cost at the new point is evaluated once: its errors are kept for the
next linearisation. Everything, the sparse pattern, ordering and symbolic factorisation included, is built per
`optimize` call and counted in solve_seconds.
A step that raises the cost switches the solver to Levenberg-Marquardt: the step is recomputed with damping
λ diag(H), λ grows x10 per rejection and shrinks /10 per accepted step.
Stops when the relative cost decrease < relative_tolerance, or the absolute decrease < absolute_tolerance
(both as GTSAM's NonlinearOptimizerParams), or the step norm < step_tolerance, or after max_iterations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vslam.backend.graph import PoseGraph
from vslam.backend.kernels import KernelSpec, RobustKernel, edge_losses_and_weights, resolve_kernels
from vslam.backend.linear_system import NormalEquations, resolve_linear_solver
from vslam.backend.edge_blocks import EdgeBlocks
from vslam.backend.information import check_information, sqrt_information
from vslam.backend.residuals import Group
from vslam.errors import VslamError


@dataclass(frozen=True)
class IterationLog:
    """One optimiser iteration: cost after it, step norm (tangent units), LM damping (0 for GN), wall time (s)."""

    iteration: int
    cost: float
    step_norm: float
    damping: float
    seconds: float
    rejected_steps: int = 0


@dataclass
class OptimizationResult:
    """Optimised poses (N, d, d) in node order with costs (GTSAM convention), iteration log and timing."""

    poses: np.ndarray
    node_ids: list[int]
    initial_cost: float
    final_cost: float
    iterations: int
    converged: bool
    stop_reason: str
    solve_seconds: float
    solver: str
    log: list[IterationLog] = field(default_factory=list)

    def to_graph(self, graph: PoseGraph) -> PoseGraph:
        """A copy of `graph` carrying the optimised poses."""
        return graph.with_poses(self.poses)

    def summary(self) -> dict:
        """JSON-ready summary: initial_cost, final_cost, iterations, solve_seconds, converged, stop_reason."""
        return {
            "initial_cost": float(self.initial_cost),
            "final_cost": float(self.final_cost),
            "iterations": int(self.iterations),
            "solve_seconds": float(self.solve_seconds),
            "converged": bool(self.converged),
            "stop_reason": self.stop_reason,
            "solver": self.solver,
        }


class PoseGraphProblem:
    """Everything fixed during an optimisation: group, inverse measurements, information, kernels, sparse pattern."""

    def __init__(
        self,
        graph: PoseGraph,
        kernel: KernelSpec = None,
        edge_mask: np.ndarray | None = None,
        linear_solver: str = "auto",
    ) -> None:
        """Problem of all edges of `graph`, or only of those where edge_mask (E,) is True.

        linear_solver: 'auto' (CHOLMOD if scikit-sparse is installed, else SuperLU), 'cholmod' or 'superlu'.
        """
        e = graph.edges()
        sel = slice(None) if edge_mask is None else np.asarray(edge_mask, dtype=bool)
        self.graph = graph
        self.group = Group(graph.dim)
        self.k = graph.tangent_dim
        self.i, self.j = e.i[sel], e.j[sel]
        self.Z_inv = self.group.inverse(e.measurements[sel])
        self.information = e.information[sel]
        self.is_loop = e.is_loop[sel]
        self.fixed = graph.fixed_mask
        if len(self.fixed) and not self.fixed.any():
            # Relative measurements leave the global pose free (the gauge): hold the first node where it is.
            self.fixed[0] = True
        self.kernels = resolve_kernels(kernel)
        self.robust = any(k is not None for k in self.kernels.values())
        self.linear_solver = resolve_linear_solver(linear_solver)  # fails here, not at the first solve
        self._system: NormalEquations | None = None
        R, failed = sqrt_information(self.information)
        if failed.any():
            raise VslamError(_not_positive_definite_message(graph, np.flatnonzero(_sel_mask(sel, len(e)))[failed]))
        self.edge_blocks = EdgeBlocks(self.group, self.i, self.j, self.Z_inv, self.information, R)
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._edge_is_loop = self.is_loop  # in edge_blocks' order (`system` may reorder the edges)

    @property
    def system(self) -> NormalEquations:
        """Sparse pattern, ordering and symbolic factorisation, built on first use (cost-only users skip it)."""
        if self._system is None:
            self._system = NormalEquations(
                self.graph.num_nodes, self.k, self.i, self.j, self.fixed, self.linear_solver
            )
            self.edge_blocks.orient(self._system.flipped, self._system.edge_order)
            self._edge_is_loop = self.edge_blocks.internal(self.is_loop)
            self._cache = None  # errors in the edges' new order
        return self._system

    def squared_errors(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Errors e (E, k) and squared whitened errors s = e^T Ω e (E,) at poses (N, d, d)."""
        e, s = self._squared_errors(poses)
        return self.edge_blocks.public(e), self.edge_blocks.public(s)

    def _squared_errors(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Errors and squared whitened errors in `edge_blocks`' edge order, kept for a linearisation there."""
        e, s = self.edge_blocks.squared_errors(poses)
        # Kept for a linearisation at the same poses (the accepted step's cost check precedes it).
        self._cache = (poses, e, s)
        return e, s

    def losses_and_weights(self, s: np.ndarray, edge_weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Per-edge robust losses and IRLS weights (E,), times fixed edge weights (GNC, in the edges' given order)
        when given, for squared errors s (E,) and results in `edge_blocks`' edge order."""
        if self.robust:
            loss, w = edge_losses_and_weights(s, self._edge_is_loop, self.kernels)
        else:
            loss, w = 0.5 * s, None
        if edge_weights is not None:
            edge_weights = self.edge_blocks.internal(np.asarray(edge_weights, dtype=np.float64))
            loss = loss * edge_weights
            w = edge_weights if w is None else w * edge_weights
        return loss, w

    def cost(self, poses: np.ndarray, edge_weights: np.ndarray | None = None) -> float:
        """Total cost F(X) at poses (N, d, d)."""
        _, s = self._squared_errors(poses)
        return float(np.sum(self.losses_and_weights(s, edge_weights)[0]))

    def linearize(
        self, poses: np.ndarray, edge_weights: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of H (nnz,) and gradient g (n,) of the IRLS-weighted normal equations at poses."""
        system = self.system
        cache = self._cache
        if cache is None or cache[0] is not poses:
            self._squared_errors(poses)
            cache = self._cache
        _, e, s = cache
        w = None
        if self.robust or edge_weights is not None:
            _, w = self.losses_and_weights(s, edge_weights)
        return system.assemble_rows(lambda target, out: self.edge_blocks.add_rows(e, w, target, out))

    def retract(self, poses: np.ndarray, step: np.ndarray) -> np.ndarray:
        """Poses with free nodes moved by step (free, k) on the manifold, X ⊞ d = X Exp(d)."""
        return self.group.retract_nodes(poses, self.system.free_nodes, step)


def _sel_mask(sel: slice | np.ndarray, num_edges: int) -> np.ndarray:
    """Boolean mask (E,) of the edges a problem uses (all for a full slice)."""
    return np.ones(num_edges, dtype=bool) if isinstance(sel, slice) else sel


def _not_positive_definite_message(graph: PoseGraph, edges: np.ndarray) -> str:
    """One line naming the first edges (indices into graph.edges(), node ids) whose information is not PD."""
    id_i, id_j = graph.edge_node_ids()
    check = check_information(graph.edges().information[edges[:5]])
    named = ", ".join(
        f"#{int(k)} ({int(id_i[k])} -> {int(id_j[k])}, smallest/largest eigenvalue {r:.3g})"
        for k, r in zip(edges[:5].tolist(), check.eigenvalue_ratio.tolist())
    )
    return (
        f"{len(edges)} edge(s) have an information matrix that is not positive definite: {named}; the cost would "
        "not be a sum of squares. Repair them (vslam.backend.information.project_to_positive_definite, as "
        "read_g2o does) or fix the code that made them"
    )


def unanchored_nodes(graph: PoseGraph, i: np.ndarray, j: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Node indices not connected through edges (i, j) (E,) to any fixed node (N,): their poses are not defined."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    N = graph.num_nodes
    A = coo_matrix((np.ones(len(i)), (i, j)), shape=(N, N))
    _, label = connected_components(A, directed=False)
    anchored = np.zeros(label.max() + 1 if N else 0, dtype=bool)
    anchored[label[fixed]] = True
    return np.flatnonzero(~anchored[label])


def _singular_message(problem: "PoseGraphProblem", damping: float) -> str:
    """Why the normal equations could not be solved: the nodes without an anchor, or a numerically singular H."""
    loose = unanchored_nodes(problem.graph, problem.i, problem.j, problem.fixed)
    ids = problem.graph.node_ids
    if len(loose):
        named = ", ".join(str(ids[n]) for n in loose[:5].tolist())
        return (
            f"the linear system is singular: {len(loose)} node(s) ({named}{', ...' if len(loose) > 5 else ''}) are "
            "not connected by edges to a fixed node; add edges to them or fix one node per piece of the graph"
        )
    return (
        f"the linear system is singular even with Levenberg-Marquardt damping {damping:.1e}; the information "
        "matrices leave some direction unconstrained (check their smallest eigenvalues)"
    )


def graph_cost(graph: PoseGraph, kernel: KernelSpec = None) -> float:
    """Cost of a graph at its current poses, GTSAM's convention (0.5 Σ e^T Ω e without a kernel)."""
    return PoseGraphProblem(graph, kernel).cost(graph.poses)


def optimize(
    graph: PoseGraph,
    solver: str = "gn",
    kernel: KernelSpec = None,
    max_iterations: int = 100,
    relative_tolerance: float = 1e-5,
    absolute_tolerance: float = 1e-5,
    step_tolerance: float = 1e-10,
    initial_damping: float = 1e-5,
    edge_weights: np.ndarray | None = None,
    problem: PoseGraphProblem | None = None,
    initial_poses: np.ndarray | None = None,
    verbose: bool = False,
) -> OptimizationResult:
    """Optimise the poses of `graph` (left unchanged) by Gauss-Newton ('gn') or Levenberg-Marquardt ('lm').

    kernel: None, a RobustKernel or name for every edge, or {'odometry': ..., 'loop': ...}. Fixed nodes stay put;
    with none fixed, the first node is held (the gauge).

    edge_weights (E,) scale each edge's cost (GNC); problem reuses a prebuilt PoseGraphProblem of this graph;
    initial_poses (N, d, d) replaces the graph's poses as the starting point.
    """
    if solver not in ("gn", "lm"):
        raise ValueError(f"solver must be 'gn' or 'lm', got {solver!r}")
    start = time.perf_counter()
    problem = problem if problem is not None else PoseGraphProblem(graph, kernel)
    poses = (graph.poses if initial_poses is None else np.asarray(initial_poses, dtype=np.float64)).copy()
    problem.system  # noqa: B018 - set-up first: it orders the edges, which the first cost's cache depends on
    cost = problem.cost(poses, edge_weights)
    if not np.isfinite(cost):
        raise VslamError(
            f"the initial cost is {cost} (an overflow: poses or measurements too large to compose); check the "
            "graph's values"
        )
    initial_cost = cost
    damping = initial_damping if solver == "lm" else 0.0
    log: list[IterationLog] = []
    converged, reason = False, "max_iterations"
    if verbose:
        print(f"{'iter':>4} {'cost':>16} {'step':>10} {'lambda':>8} {'time_s':>8}")
        print(f"{0:>4} {cost:>16.9g} {'':>10} {'':>8} {0.0:>8.3f}")
    iteration = 0
    if problem.system.n == 0 or len(problem.i) == 0:
        converged, reason = True, "nothing to optimise"
    while not converged and iteration < max_iterations:
        iteration += 1
        data, grad = problem.linearize(poses, edge_weights)
        rejected = 0
        singular = False
        while True:
            try:
                step = problem.system.solve(data, grad, damping)
                singular = False
            except np.linalg.LinAlgError:
                singular = True
                if damping == 0.0 and len(unanchored_nodes(problem.graph, problem.i, problem.j, problem.fixed)):
                    raise VslamError(_singular_message(problem, damping)) from None
                new_cost = np.inf
            else:
                new_poses = problem.retract(poses, step)
                new_cost = problem.cost(new_poses, edge_weights)
            if np.isfinite(new_cost) and new_cost <= cost:
                break
            # The step raised the cost (or H was singular): fall back to (more) Levenberg-Marquardt damping.
            rejected += 1
            damping = initial_damping if damping == 0.0 else damping * 10.0
            if damping > 1e10:
                break
        if damping > 1e10 and singular:
            raise VslamError(_singular_message(problem, damping / 10.0))
        if damping > 1e10:
            converged, reason = True, "no cost decrease even with strong damping (local minimum)"
            iteration -= 1
            break
        # Not np.linalg.norm: its BLAS dot is multi-threaded and, spinning on a loaded machine, took 6 ms here.
        step_norm = float(np.sqrt(np.sum(step * step)))
        decrease = cost - new_cost
        poses, old_cost, cost = new_poses, cost, new_cost
        log.append(IterationLog(iteration, cost, step_norm, damping, time.perf_counter() - start, rejected))
        if verbose:
            print(f"{iteration:>4} {cost:>16.9g} {step_norm:>10.3e} {damping:>8.1e} {log[-1].seconds:>8.3f}")
        if damping > 0.0:
            damping = max(damping / 10.0, 1e-12)
        if decrease <= relative_tolerance * old_cost:
            converged, reason = True, "relative cost decrease below tolerance"
        elif decrease <= absolute_tolerance:
            converged, reason = True, "absolute cost decrease below tolerance"
        elif step_norm <= step_tolerance:
            converged, reason = True, "step norm below tolerance"
    solver_used = solver if not any(entry.damping > 0 for entry in log) or solver == "lm" else "gn+lm"
    return OptimizationResult(
        poses=poses,
        node_ids=graph.node_ids,
        initial_cost=initial_cost,
        final_cost=cost,
        iterations=iteration,
        converged=converged,
        stop_reason=reason,
        solve_seconds=time.perf_counter() - start,
        solver=solver_used,
        log=log,
    )


__all__ = ["IterationLog", "OptimizationResult", "PoseGraphProblem", "RobustKernel", "graph_cost", "optimize"]
