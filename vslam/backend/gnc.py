"""Graduated Non-Convexity (Yang, Antonante, Tzoumas, Carlone, RA-L 2020) for pose graphs with many false loops.

The robust cost Σ ρ_μ(s_ij) (s = e^T Ω e) with a truncated-least-squares (TLS) or Geman-McClure (GM) surrogate
is minimised by alternating (a) a weighted least-squares solve (our Gauss-Newton with fixed edge weights, warm
started) and (b) the closed-form weight update of the paper, while μ moves the surrogate from convex to the
original loss. Known inliers (by default the odometry edges, as GTSAM's knownInliers) keep weight 1.

The inlier threshold c̄^2 on s is the chi-square quantile of the edge dimension k at `probability` (per edge,
GTSAM's setInlierCostThresholdsAtProbability). TLS then rejects the true loops that are the most inconsistent
at its own solution, about a share 1 - probability of them: a number that grows with the graph, and a region
whose loops are all rejected drifts with its odometry. So GNC's verdict is followed by a re-admission
(`readmit`, on by default, `_readmit`): the rejected edges, most consistent first, are tried back a batch at a
time; a batch joins when, solved with it, twice the cost increase (its joint innovation) is at most the batch
size times the family-wise bound c_F^2 (the chi-square quantile at probability^(1/m) for the m tested edges,
Šidák's correction: all true inliers are within it together with `probability`), and each of its edges ends
within c_F^2. The family-wise bound inside GNC instead makes GNC itself fragile (M3500 + 100 false loops: a false
loop kept at 0.99, 22 m RMSE at 0.95), and a per-edge test without the joint one cannot tell a drifting region.
Measured on a generated 10k-pose Manhattan world (4630 true loops, noise as the information says) + 500 random
false loops, per-edge 0.95: GNC rejects 240 true loops (0.064 m RMSE from the clean optimum; GTSAM's GNC-TLS,
same threshold and known inliers, rejects the same number, 0.064 m); re-admission brings the 240 back and no
false loop (2e-6 m). Limitation: on M3500 + 100 false loops at probability 0.999 (c_F^2 = 35) one false loop
joins (0.04 m): M3500's information is ~100x weaker than its noise, so a false loop that bends the graph a
little is, by the numbers, consistent; at 0.95 and 0.99 none does.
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


def inlier_threshold(probability: float, dof: int, num_tested: int = 1) -> float:
    """Bound c̄^2 on s = e^T Ω e (whitened units, squared) that all of num_tested inliers of dimension dof pass
    together with `probability`: the chi-square(dof) quantile at probability^(1/num_tested)."""
    from scipy.stats import chi2  # imported here: scipy.stats is slow to import

    if not 0.0 < probability < 1.0:
        raise ValueError(f"GNC probability must be in (0, 1), got {probability}")
    alpha = -np.expm1(np.log(probability) / max(num_tested, 1))  # per-edge 1 - p^(1/m), without cancellation
    return float(chi2.isf(alpha, df=dof))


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
    readmit: bool = True,
    mu_step: float = 1.4,
    max_outer_iterations: int = 200,
    weights_tolerance: float = 1e-4,
    inner_max_iterations: int = 30,
    inner_relative_tolerance: float = 1e-5,
    verbose: bool = False,
) -> GncResult:
    """Optimise `graph` by GNC; known_inliers is 'odometry', None or a boolean mask (E,) of edges kept at weight 1;
    probability: of an inlier passing GNC's per-edge threshold, and of all tested inliers passing the
    re-admission's family-wise bound; readmit: try the rejected edges back afterwards (module docstring)."""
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
    c2 = inlier_threshold(probability, problem.k)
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
    # Final polish on the inlier set with binary weights, so the result is an exact least-squares optimum; then
    # the re-admission of wrongly rejected loops (see the module docstring).
    final = optimize(graph, problem=PoseGraphProblem(graph, edge_mask=inliers), initial_poses=poses)
    inner_total += final.iterations
    if readmit and np.any(~inliers):
        final, inliers, trials = _readmit(graph, problem, final, inliers, ~known, probability)
        inner_total += trials
        readmitted = int(np.count_nonzero(inliers & (weights <= 0.5)))
        weights = np.where(inliers, 1.0, weights)
        if readmitted:
            reason += f"; {readmitted} rejected edges re-admitted (joint innovation test)"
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


def _readmit(
    graph: PoseGraph, problem: PoseGraphProblem, solution: OptimizationResult, inliers: np.ndarray,
    tested: np.ndarray, probability: float, trial_iterations: int = 3,
) -> tuple[OptimizationResult, np.ndarray, int]:
    """Re-admit rejected edges that are consistent with the inliers (module docstring): the solution, the new
    inlier mask (E,) and the Gauss-Newton iterations spent; tested (E,) marks the edges GNC could reject.

    Candidates are tried in order of s at the current solution, a batch at a time (at most trial_iterations
    Gauss-Newton iterations from the current solution: a consistent batch converges in two, a shortened
    inconsistent one only fails sooner). A failed batch is halved; after a success the next batch has the same
    size; the search ends when a single candidate fails. The solution is then polished on the new inliers."""
    c2_family = inlier_threshold(probability, problem.k, int(np.count_nonzero(tested)))
    inliers = inliers.copy()
    spent = 0
    _, s = problem.squared_errors(solution.poses)
    candidates = np.flatnonzero(~inliers)
    candidates = candidates[np.argsort(s[candidates], kind="stable")]
    size = len(candidates)
    joined = False
    while len(candidates) and size >= 1:
        batch = candidates[:size]
        trial = inliers.copy()
        trial[batch] = True
        res = optimize(graph, problem=PoseGraphProblem(graph, edge_mask=trial), initial_poses=solution.poses,
                       max_iterations=trial_iterations)
        spent += res.iterations
        _, s_new = problem.squared_errors(res.poses)
        joint = 2.0 * (res.final_cost - solution.final_cost)
        if joint <= len(batch) * c2_family and np.all(s_new[batch] <= c2_family):
            inliers, solution, joined = trial, res, True
            rest = candidates[size:]
            candidates = rest[np.argsort(s_new[rest], kind="stable")]
            size = min(size, len(candidates))
        else:
            size //= 2
    if joined:
        solution = optimize(graph, problem=PoseGraphProblem(graph, edge_mask=inliers), initial_poses=solution.poses)
        spent += solution.iterations
    return solution, inliers, spent
