"""The same pose graph built and optimised in GTSAM (BetweenFactorPose3/Pose2, robust noise models, GN/LM/GNC).

Fixed nodes become PriorFactors with a tight isotropic sigma (their error is 0 at the start and at the optimum, so
costs equal ours). Kernel widths are in whitened-error units as in `vslam.backend.kernels`; DCS's GTSAM parameter
is in squared units, so it gets width^2.
"""

from __future__ import annotations

import time

import numpy as np

from vslam.backend.gauss_newton import IterationLog, OptimizationResult
from vslam.backend.graph import PoseGraph
from vslam.backend.kernels import KernelSpec, RobustKernel, resolve_kernels

PRIOR_SIGMA = 1e-6


def _mestimator(kernel: RobustKernel):
    """GTSAM mEstimator equal to one of our kernels."""
    import gtsam

    m = gtsam.noiseModel.mEstimator
    factories = {
        "huber": lambda k: m.Huber.Create(k),
        "cauchy": lambda k: m.Cauchy.Create(k),
        "tukey": lambda k: m.Tukey.Create(k),
        "gm": lambda k: m.GemanMcClure.Create(k),
        "dcs": lambda k: m.DCS.Create(k * k),
    }
    return factories[kernel.name](float(kernel.width))


def pose_values(graph: PoseGraph, poses: np.ndarray | None = None):
    """gtsam.Values with Pose3/Pose2 keyed by node id, from the graph's poses or the given (N, d, d) poses."""
    import gtsam

    poses = graph.poses if poses is None else poses
    values = gtsam.Values()
    make = gtsam.Pose3 if graph.dim == 3 else gtsam.Pose2
    for nid, T in zip(graph.node_ids, poses):
        values.insert(nid, make(T) if graph.dim == 3 else gtsam.Pose2(T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])))
    return values


def poses_from_values(graph: PoseGraph, values) -> np.ndarray:
    """Poses (N, d, d) in the graph's node order from gtsam.Values keyed by node id."""
    at = values.atPose3 if graph.dim == 3 else values.atPose2
    return np.stack([at(nid).matrix() for nid in graph.node_ids])


def build_factor_graph(graph: PoseGraph, kernel: KernelSpec = None):
    """gtsam.NonlinearFactorGraph of the graph's between factors (robust per edge kind) plus priors on fixed nodes."""
    import gtsam

    kernels = resolve_kernels(kernel)
    e = graph.edges()
    id_i, id_j = graph.edge_node_ids()
    fg = gtsam.NonlinearFactorGraph()
    between = gtsam.BetweenFactorPose3 if graph.dim == 3 else gtsam.BetweenFactorPose2
    for a, b, Z, info, loop in zip(id_i.tolist(), id_j.tolist(), e.measurements, e.information, e.is_loop):
        noise = gtsam.noiseModel.Gaussian.Information(info)
        k = kernels["loop" if loop else "odometry"]
        if k is not None:
            noise = gtsam.noiseModel.Robust.Create(_mestimator(k), noise)
        meas = gtsam.Pose3(Z) if graph.dim == 3 else gtsam.Pose2(Z[0, 2], Z[1, 2], np.arctan2(Z[1, 0], Z[0, 0]))
        fg.add(between(a, b, meas, noise))
    prior = gtsam.PriorFactorPose3 if graph.dim == 3 else gtsam.PriorFactorPose2
    fixed_noise = gtsam.noiseModel.Isotropic.Sigma(graph.tangent_dim, PRIOR_SIGMA)
    for nid in graph.fixed_ids:
        T = graph.pose(nid)
        p = gtsam.Pose3(T) if graph.dim == 3 else gtsam.Pose2(T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0]))
        fg.add(prior(nid, p, fixed_noise))
    return fg


def optimize_gtsam(
    graph: PoseGraph,
    solver: str = "gn",
    kernel: KernelSpec = None,
    gnc: bool = False,
    max_iterations: int = 100,
    relative_tolerance: float = 1e-5,
    absolute_tolerance: float = 1e-5,
    gnc_loss: str = "tls",
    gnc_probability: float = 0.95,
    verbose: bool = False,
) -> OptimizationResult:
    """Optimise with GTSAM's GaussNewton/LevenbergMarquardt (or its GncOptimizer, odometry edges known inliers).

    GNC's inlier threshold: GTSAM's per-edge chi-square quantile at gnc_probability (as `gnc_optimize`). With gnc
    the result is a GncResult: GNC's final edge weights and inliers (weight > 0.5)."""
    import gtsam

    if solver not in ("gn", "lm"):
        raise ValueError(f"solver must be 'gn' or 'lm', got {solver!r}")
    fg = build_factor_graph(graph, None if gnc else kernel)
    values = pose_values(graph)
    start = time.perf_counter()
    initial_cost = fg.error(values)
    params = gtsam.GaussNewtonParams() if solver == "gn" else gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tolerance)
    params.setAbsoluteErrorTol(absolute_tolerance)
    log: list[IterationLog] = []
    if gnc:
        gparams = gtsam.GncGaussNewtonParams(params) if solver == "gn" else gtsam.GncLMParams(params)
        gparams.setLossType(gtsam.GncLossType.TLS if gnc_loss == "tls" else gtsam.GncLossType.GM)
        known = np.flatnonzero(~graph.edges().is_loop).tolist()
        known += list(range(graph.num_edges, graph.num_edges + len(graph.fixed_ids)))  # the priors
        gparams.setKnownInliers(known)
        opt_cls = gtsam.GncGaussNewtonOptimizer if solver == "gn" else gtsam.GncLMOptimizer
        opt = opt_cls(fg, values, gparams)
        opt.setInlierCostThresholdsAtProbability(gnc_probability)
        result = opt.optimize()
        weights = np.asarray(opt.getWeights())
        # Report the GNC objective: the weighted cost, i.e. that of the edges kept as inliers (as our gnc does).
        final = float(sum(w * fg.at(k).error(result) for k, w in enumerate(weights.tolist()) if w > 0.0))
        iterations, converged = 0, True
        reason = f"GNC finished, {int(np.sum(weights[: graph.num_edges] > 0.5))} of {graph.num_edges} edges inliers"

        log.append(IterationLog(1, final, float("nan"), 0.0, time.perf_counter() - start))
    else:
        opt = gtsam.GaussNewtonOptimizer(fg, values, params) if solver == "gn" else \
            gtsam.LevenbergMarquardtOptimizer(fg, values, params)
        if verbose:
            print(f"{'iter':>4} {'cost':>16} {'time_s':>8}")
            print(f"{0:>4} {initial_cost:>16.9g} {0.0:>8.3f}")
        # Iterate by hand (same rule as GTSAM's checkConvergence) to log every iteration.
        cost, converged, reason = initial_cost, False, "max_iterations"
        while opt.iterations() < max_iterations:
            opt.iterate()
            new_cost = opt.error()
            log.append(IterationLog(opt.iterations(), new_cost, float("nan"), 0.0, time.perf_counter() - start))
            if verbose:
                print(f"{opt.iterations():>4} {new_cost:>16.9g} {log[-1].seconds:>8.3f}")
            decrease = cost - new_cost
            cost = new_cost
            if decrease <= relative_tolerance * (cost + decrease) or decrease <= absolute_tolerance:
                converged, reason = True, "relative or absolute cost decrease below tolerance"
                break
        result, iterations, final = opt.values(), opt.iterations(), opt.error()
    seconds = time.perf_counter() - start
    fields = {}
    result_type = OptimizationResult
    if gnc:
        from vslam.backend.gnc import GncResult

        result_type = GncResult
        fields = dict(weights=weights[: graph.num_edges], inliers=weights[: graph.num_edges] > 0.5)
    return result_type(
        poses=poses_from_values(graph, result),
        node_ids=graph.node_ids,
        initial_cost=initial_cost,
        final_cost=final,
        iterations=iterations,
        converged=converged,
        stop_reason=reason,
        solve_seconds=seconds,
        solver=f"gtsam-{'gnc-' if gnc else ''}{solver}",
        log=log,
        **fields,
    )
