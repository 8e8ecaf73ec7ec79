"""What an optimisation did to a graph's edges: the repairs made on reading, the edges a kernel or GNC rejected,
and the final cost split into odometry and loop edges (GTSAM's convention, 0.5 Σ ρ(e^T Ω e))."""

from __future__ import annotations

import numpy as np

from vslam.backend.edge_blocks import whitened_squares
from vslam.backend.gauss_newton import OptimizationResult
from vslam.backend.graph import PoseGraph
from vslam.backend.information import sqrt_information
from vslam.backend.kernels import KernelSpec, edge_losses_and_weights, resolve_kernels
from vslam.backend.residuals import Group, between_errors

KERNEL_REJECTION_WEIGHT = 0.1  # a kernel "rejects" an edge whose IRLS weight at the solution is below this


def squared_errors_at(graph: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """Squared whitened errors s = e^T Ω e (E,) of every edge of `graph` at poses (N, d, d), in edge order."""
    e = graph.edges()
    group = Group(graph.dim)
    err = between_errors(group, poses, e.i, e.j, group.inverse(e.measurements))
    R, _ = sqrt_information(e.information)
    return whitened_squares(R, err)


def cost_by_kind(
    graph: PoseGraph, poses: np.ndarray, kernel: KernelSpec = None, edge_weights: np.ndarray | None = None
) -> dict[str, float]:
    """Cost at poses (N, d, d) of the odometry and of the loop edges ({'odometry', 'loop'}), with the kernel and
    per-edge weights (E,) (GNC's) the optimiser used; the two sum to its final cost."""
    is_loop = graph.edges().is_loop
    loss, _ = edge_losses_and_weights(squared_errors_at(graph, poses), is_loop, resolve_kernels(kernel))
    if edge_weights is not None:
        loss = loss * edge_weights
    return {"odometry": float(np.sum(loss[~is_loop])), "loop": float(np.sum(loss[is_loop]))}


def rejected_edges(graph: PoseGraph, result: OptimizationResult, kernel: KernelSpec = None) -> tuple[np.ndarray, str]:
    """Indices of the edges the optimiser rejected and by what: GNC's outliers (weight <= 0.5), else the edges
    whose kernel weight at the solution is below KERNEL_REJECTION_WEIGHT ('kernel'), else none ('none')."""
    inliers = getattr(result, "inliers", None)
    if inliers is not None:
        return np.flatnonzero(~np.asarray(inliers, dtype=bool)), "gnc"
    kernels = resolve_kernels(kernel)
    if all(k is None for k in kernels.values()):
        return np.zeros(0, dtype=np.int64), "none"
    s = squared_errors_at(graph, result.poses)
    _, w = edge_losses_and_weights(s, graph.edges().is_loop, kernels)
    return np.flatnonzero(w < KERNEL_REJECTION_WEIGHT), "kernel"


def optimization_report(
    graph: PoseGraph, result: OptimizationResult, kernel: KernelSpec = None, read: dict | None = None
) -> dict:
    """JSON-ready report: edges repaired on reading (index, node ids, line), edges rejected (index, node ids) and
    by whom, the final cost split into odometry and loop; `read` is `ReadReport.summary()` of the file."""
    id_i, id_j = graph.edge_node_ids()
    read = read or {}
    repaired = [
        {"edge": int(k), "i": int(id_i[k]), "j": int(id_j[k]), "line": int(line)}
        for k, line in zip(read.get("repaired_edges", []), read.get("repaired_lines", []))
    ]
    rejected, by = rejected_edges(graph, result, kernel)
    inliers = getattr(result, "inliers", None)
    weights = None if inliers is None else np.asarray(inliers, dtype=np.float64)
    split = cost_by_kind(graph, result.poses, None if inliers is not None else kernel, weights)
    return {
        "edges_repaired": repaired,
        "edges_rejected": [{"edge": int(k), "i": int(id_i[k]), "j": int(id_j[k])} for k in rejected.tolist()],
        "rejected_by": by,
        "cost_odometry": split["odometry"],
        "cost_loop": split["loop"],
        "pieces": int(read.get("pieces", 1)),
        "anchored_nodes": list(read.get("anchored_nodes", [])),
        "dropped_self_loop_lines": list(read.get("dropped_self_loop_lines", [])),
    }


def report_lines(report: dict, limit: int = 10) -> list[str]:
    """The report as a few human lines (at most `limit` edges named per line)."""

    def named(edges: list[dict]) -> str:
        text = ", ".join(f"{e['i']}->{e['j']}" + (f" (line {e['line']})" if "line" in e else "") for e in edges[:limit])
        return text + (", ..." if len(edges) > limit else "")

    rep, rej = report["edges_repaired"], report["edges_rejected"]
    lines = [f"edges repaired on reading: {len(rep)}" + (f": {named(rep)}" if rep else "")]
    if report["rejected_by"] != "none":
        lines.append(f"edges rejected by {report['rejected_by']}: {len(rej)}" + (f": {named(rej)}" if rej else ""))
    if report["pieces"] > 1:
        lines.append(f"graph in {report['pieces']} pieces, anchored nodes: {report['anchored_nodes'][:limit]}")
    total = report["cost_odometry"] + report["cost_loop"]
    lines.append(
        f"final cost {total:.9g} = odometry {report['cost_odometry']:.9g} + loop {report['cost_loop']:.9g}"
    )
    return lines
