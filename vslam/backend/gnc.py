"""Graduated Non-Convexity (Yang, Antonante, Tzoumas, Carlone, RA-L 2020) for pose graphs with many false loops.

The robust cost Σ ρ_μ(s_ij) (s = e^T Ω e) with a truncated-least-squares (TLS) or Geman-McClure (GM) surrogate
is minimised by alternating (a) a weighted least-squares solve (our Gauss-Newton with fixed edge weights, warm
started) and (b) the closed-form weight update of the paper, while μ moves the surrogate from convex to the
original loss. Known inliers (by default the odometry edges) keep weight 1.
The inlier threshold c̄^2 on s is the chi-square quantile of the edge dimension at `probability`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from vslam.backend.gauss_newton import IterationLog, OptimizationResult, PoseGraphProblem, optimize
from vslam.backend.graph import PoseGraph


@dataclass
class GncResult(OptimizationResult):
    """OptimizationResult plus the final edge weights (E,) in [0, 1] and the inlier mask (weight > 0.5)."""

    weights: np.ndarray | None = None
    inliers: np.ndarray | None = None


def tls_weights(s: np.ndarray, mu: float, c2: float) -> np.ndarray:
    """TLS GNC weights (Yang et al. eq. 14) of squared whitened errors s for control parameter mu and threshold c2."""
    lo, hi = mu / (mu + 1.0) * c2, (mu + 1.0) / mu * c2
    mid = np.sqrt(c2 * mu * (mu + 1.0) / np.maximum(s, 1e-300)) - mu
    return np.where(s <= lo, 1.0, np.where(s >= hi, 0.0, np.clip(mid, 0.0, 1.0)))


def gm_weights(s: np.ndarray, mu: float, c2: float) -> np.ndarray:
    """Geman-McClure GNC weights (Yang et al. eq. 12) (mu c2 / (s + mu c2))^2."""
    return (mu * c2 / (s + mu * c2)) ** 2


def gnc_optimize(
    graph: PoseGraph,
    loss: str = "tls",
    probability: float = 0.99,
    known_inliers: np.ndarray | str | None = "odometry",
    mu_step: float = 1.4,
    max_outer_iterations: int = 200,
    weights_tolerance: float = 1e-4,
    inner_max_iterations: int = 30,
    inner_relative_tolerance: float = 1e-5,
    verbose: bool = False,
) -> GncResult:
    """Optimise `graph` by GNC; known_inliers is 'odometry', None or a boolean mask (E,) of edges kept at weight 1."""
    if loss not in ("tls", "gm"):
        raise ValueError(f"GNC loss must be 'tls' or 'gm', got {loss!r}")
    start = time.perf_counter()
    problem = PoseGraphProblem(graph)
    E = len(problem.i)
    if isinstance(known_inliers, str):
        if known_inliers != "odometry":
            raise ValueError("known_inliers must be 'odometry', None or a boolean mask over the edges")
        known = ~problem.is_loop
    elif known_inliers is None:
        known = np.zeros(E, dtype=bool)
    else:
        known = np.asarray(known_inliers, dtype=bool)
    from scipy.stats import chi2  # imported here: scipy.stats is slow to import

    c2 = float(chi2.ppf(probability, df=problem.k))
    weights = np.ones(E)
    res = optimize(graph, problem=problem, max_iterations=inner_max_iterations,
                   relative_tolerance=inner_relative_tolerance)
    initial_cost, poses = res.initial_cost, res.poses
    log: list[IterationLog] = []
    inner_total = res.iterations
    _, s = problem.squared_errors(poses)
    s_max = float(np.max(s[~known])) if np.any(~known) else 0.0
    if s_max <= c2:
        # Every edge is already an inlier: plain least squares is the answer.
        mu = None
    elif loss == "tls":
        mu = c2 / max(2.0 * s_max - c2, 1e-12)
    else:
        mu = 2.0 * s_max / c2
    outer = 0
    active_problem: PoseGraphProblem | None = None
    active_mask = np.ones(E, dtype=bool)
    converged = mu is None
    reason = "all residuals below the inlier threshold" if converged else "max_outer_iterations"
    while not converged and outer < max_outer_iterations:
        outer += 1
        w = tls_weights(s, mu, c2) if loss == "tls" else gm_weights(s, mu, c2)
        w[known] = 1.0
        weights = w
        # Edges at weight 0 leave the sparse pattern: random false loops otherwise ruin the fill-reducing ordering.
        active = weights > 0.0
        if active_problem is None or not np.array_equal(active, active_mask):
            active_mask = active
            active_problem = PoseGraphProblem(graph, edge_mask=active)
        res = optimize(
            graph, problem=active_problem, edge_weights=weights[active], max_iterations=inner_max_iterations,
            relative_tolerance=inner_relative_tolerance, initial_poses=poses,
        )
        poses = res.poses
        inner_total += res.iterations
        _, s = problem.squared_errors(poses)
        log.append(IterationLog(outer, res.final_cost, float("nan"), float(mu), time.perf_counter() - start))
        if verbose:
            n_in = int(np.sum(weights > 0.5))
            print(f"GNC {outer:>3} mu={mu:.4g} cost={res.final_cost:.6g} inliers={n_in}/{E} inner={res.iterations}")
        if loss == "tls":
            binary = np.all((weights < weights_tolerance) | (weights > 1.0 - weights_tolerance))
            if binary and outer > 1:
                converged, reason = True, "weights converged to 0/1"
            mu *= mu_step
        else:
            if mu <= 1.0:
                converged, reason = True, "surrogate reached the Geman-McClure loss (mu = 1)"
            mu = max(mu / mu_step, 1.0)
    inliers = weights > 0.5
    # Final polish on the inlier set with binary weights, so the result is an exact least-squares optimum.
    final = optimize(graph, problem=PoseGraphProblem(graph, edge_mask=inliers), initial_poses=poses)
    inner_total += final.iterations
    return GncResult(
        poses=final.poses,
        node_ids=graph.node_ids,
        initial_cost=initial_cost,
        final_cost=final.final_cost,
        iterations=inner_total,
        converged=converged and final.converged,
        stop_reason=f"GNC-{loss.upper()} {outer} outer iterations: {reason}",
        solve_seconds=time.perf_counter() - start,
        solver=f"gnc-{loss}",
        log=log,
        weights=weights,
        inliers=inliers,
    )
