"""`vslam optimize`: optimise a g2o pose graph with the project's Gauss-Newton back-end (or GTSAM's) and write it."""

from __future__ import annotations

import argparse
import json
import sys

from typing import TYPE_CHECKING, TextIO

from vslam.cli.common import add_command, require

if TYPE_CHECKING:
    from vslam.backend.gauss_newton import OptimizationResult
    from vslam.backend.graph import PoseGraph
    from vslam.backend.kernels import KernelSpec


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `vslam optimize`."""
    p = add_command(
        subparsers, "optimize",
        help="optimise a g2o pose graph (own sparse Gauss-Newton, robust kernels, GNC; or GTSAM)",
        description="Optimise a pose graph in g2o format (VERTEX_SE3:QUAT/EDGE_SE3:QUAT, VERTEX_SE2/EDGE_SE2, FIX; "
        "TORO VERTEX2/EDGE2) and write the result as g2o. The first node is fixed unless the file has FIX lines. "
        "Costs are GTSAM's: 0.5 * sum of squared whitened Logmap residuals (robust loss with a kernel). "
        "Every edge is checked on reading: information matrices that are not positive definite are repaired "
        "(eigenvalues floored at 1e-6 of the largest), self-loops dropped and each piece of a disconnected graph "
        "anchored at its first node, each with a warning on stderr; --strict refuses such files instead (exit 2).",
    )
    p.add_argument("input", help="input pose graph (.g2o)")
    p.add_argument("-o", "--output", help="output pose graph (.g2o) with the optimised poses")
    p.add_argument("--solver", choices=["gn", "lm"], default="gn",
                   help="Gauss-Newton (falls back to LM damping when a step raises the cost) or Levenberg-Marquardt")
    p.add_argument("--kernel", choices=["none", "huber", "cauchy", "tukey", "gm", "dcs"], default="none",
                   help="robust kernel (IRLS) on the loop-closure edges (odometry stays quadratic unless "
                   "--kernel-all)")
    p.add_argument("--kernel-width", type=float, default=None,
                   help="kernel width in whitened-error units "
                   "(default: huber 1.345, cauchy 1, tukey 4.685, gm 1, dcs 1)")
    p.add_argument("--kernel-all", action="store_true", help="apply the kernel to odometry edges too")
    p.add_argument("--init", choices=["none", "chordal"], default="none",
                   help="initial poses: the file's (none) or chordal rotation-first initialisation (Carlone 2015)")
    p.add_argument("--gnc", action="store_true",
                   help="Graduated Non-Convexity (truncated least squares; odometry edges are known inliers)")
    p.add_argument("--gnc-loss", choices=["tls", "gm"], default="tls", help="GNC surrogate loss")
    p.add_argument("--gnc-probability", type=float, default=0.95,
                   help="chi-square probability of the GNC inlier threshold (per edge); rejected loops within the "
                   "family-wise bound (all true loops pass it with this probability) are re-admitted after GNC")
    p.add_argument("--gnc-no-readmit", action="store_true",
                   help="keep GNC's verdict as it is (no re-admission): TLS then rejects a share 1 - probability "
                   "of the true loops, as GTSAM's GNC does")
    p.add_argument("--strict", action="store_true",
                   help="refuse (exit 2) a file that reading would repair: information matrices that are not "
                   "positive definite, self-loops, a graph in pieces")
    p.add_argument("--report", action="store_true",
                   help="print the edges repaired on reading, the edges rejected by the kernel or GNC (their node "
                   "ids) and the final cost split into odometry and loop edges (also in --json)")
    p.add_argument("--backend", choices=["own", "gtsam"], default="own", help="optimiser implementation")
    p.add_argument("--max-iterations", type=int, default=100, help="iteration cap")
    p.add_argument("--relative-tolerance", type=float, default=1e-5, help="stop when the cost drops less than this")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line of stdout")
    return p


def main(args: argparse.Namespace) -> int:
    """Run `vslam optimize`; returns the exit status."""
    from vslam.backend.g2o_io import read_g2o_checked, write_g2o
    from vslam.backend.kernels import make_kernel
    from vslam.errors import VslamError

    require(args.max_iterations >= 1, "--max-iterations must be at least 1")
    try:
        kernel = make_kernel(args.kernel, args.kernel_width)
    except ValueError as exc:
        raise VslamError(str(exc)) from exc
    require(kernel is None or args.kernel_width is None or args.kernel_width > 0,
            "--kernel-width must be positive (it is in whitened-error units)")
    require(0.0 < args.gnc_probability < 1.0, "--gnc-probability must be between 0 and 1 (exclusive)")
    graph, read_report = read_g2o_checked(args.input, strict=args.strict)
    for message in read_report.warnings:
        print(f"vslam: warning: {message}", file=sys.stderr)
    if not graph.fixed_ids and graph.num_nodes:
        graph.fix(graph.node_ids[0])
    kernel_spec = kernel if args.kernel_all else {"odometry": None, "loop": kernel}
    verbose = True
    out = sys.stdout
    print(f"{args.input}: {graph}", file=out)
    try:
        result, init_seconds = _solve(args, graph, kernel_spec, verbose, out)
    except VslamError as exc:  # the solver's messages do not know the file
        raise VslamError(f"{args.input}: {exc}") from exc
    result.solve_seconds += init_seconds
    print(
        f"{result.solver}: cost {result.initial_cost:.9g} -> {result.final_cost:.9g} in {result.iterations} "
        f"iterations, {result.solve_seconds:.3f} s ({result.stop_reason})",
        file=out,
    )
    report = None
    if args.report or args.json:
        from vslam.backend.report import optimization_report, report_lines

        report = optimization_report(graph, result, None if args.gnc else kernel_spec, read_report.summary())
        if args.report:
            for line in report_lines(report):
                print(f"report: {line}", file=out)
    if args.output:
        write_g2o(args.output, result.to_graph(graph))
        print(f"wrote {args.output}", file=out)
    if args.json:
        summary = result.summary()
        summary.update(input=str(args.input), output=args.output, backend=args.backend,
                       warnings=read_report.warnings, report=report)
        print(json.dumps(summary), file=out)
    return 0


def _solve(args: argparse.Namespace, graph: PoseGraph, kernel_spec: KernelSpec, verbose: bool,
           out: TextIO) -> tuple[OptimizationResult, float]:
    """(result, initialisation seconds) of the requested initialisation and optimiser on `graph`."""
    from vslam.backend.chordal import chordal_initialization
    from vslam.backend.gauss_newton import optimize

    init_seconds = 0.0
    if args.init == "chordal":
        import time

        t0 = time.perf_counter()
        graph.set_poses(chordal_initialization(graph))
        init_seconds = time.perf_counter() - t0
        print(f"chordal initialisation: {init_seconds:.3f} s", file=out)
    if args.backend == "gtsam":
        from vslam.backend.gtsam_backend import optimize_gtsam

        result = optimize_gtsam(
            graph, solver=args.solver, kernel=kernel_spec, gnc=args.gnc, max_iterations=args.max_iterations,
            relative_tolerance=args.relative_tolerance, gnc_loss=args.gnc_loss,
            gnc_probability=args.gnc_probability, verbose=verbose,
        )
    elif args.gnc:
        from vslam.backend.gnc import gnc_optimize

        result = gnc_optimize(graph, loss=args.gnc_loss, probability=args.gnc_probability,
                              readmit=not args.gnc_no_readmit, verbose=verbose)
    else:
        result = optimize(
            graph, solver=args.solver, kernel=kernel_spec, max_iterations=args.max_iterations,
            relative_tolerance=args.relative_tolerance, verbose=verbose,
        )
    return result, init_seconds
