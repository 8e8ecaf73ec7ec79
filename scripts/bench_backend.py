#!/usr/bin/env python
"""Benchmark: our sparse Gauss-Newton vs GTSAM's GaussNewtonOptimizer on ../shared/data/posegraphs.

Same process, same start (the file's poses, first pose fixed: a prior in GTSAM), same stopping rule (relative or
absolute cost decrease below 1e-5). Solve time = optimisation only (no file reading, no graph building), best of
--repeats. Prints both final costs, iterations, times and the ratio ours / GTSAM (< 1 means we are faster), and
the ratio of CPU times (time.process_time, best of --repeats; less affected by a loaded machine than wall time).
Timings on a shared machine are indicative; the ratio is measured in the same run.
With --pieces, also where our time goes (best run): set-up (pattern, ordering, symbolic factorisation), then ms per
call of the cost, the linearisation (Jacobians, blocks, assembly), the sparse solve and the retraction.
The geometric mean of the ratios closes the table.

Then two generated graphs (`vslam.backend.synthetic_graphs`, seeded; --skip-generated leaves them out):
- office3d: 3-D, 5750 poses, loops to earlier visits, information matrices singular along one direction and
  rounded to 6 significant digits (about half end up indefinite and are repaired on reading, through a g2o file):
  our Gauss-Newton vs GTSAM's on the same repaired matrices, both from the chordal initialisation (from the
  odometry composition GN diverges: GTSAM's ends at cost 4e8).
- manhattan10k+500: a 10k-pose 2-D Manhattan world plus 500 random false loop closures: our GNC-TLS (odometry
  known inliers, per-edge chi-square 0.95, re-admission) vs GTSAM's GncGaussNewtonOptimizer (TLS, the same known
  inliers and threshold), one run each; both RMSEs against the clean graph's least-squares optimum.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "posegraphs"


PIECES = ("setup", "cost", "linearize", "solve", "retract")


class PieceTimer:
    """Wall time per call of the optimiser's pieces, by wrapping PoseGraphProblem / NormalEquations methods."""

    def __init__(self) -> None:
        from vslam.backend import gauss_newton, linear_system

        self.calls: dict[str, list[float]] = {}
        self._patched = []
        for cls, method, piece in (
            (linear_system.NormalEquations, "__init__", "setup"),
            (gauss_newton.PoseGraphProblem, "cost", "cost"),
            (gauss_newton.PoseGraphProblem, "linearize", "linearize"),
            (linear_system.NormalEquations, "solve", "solve"),
            (gauss_newton.PoseGraphProblem, "retract", "retract"),
        ):
            original = getattr(cls, method)
            self._patched.append((cls, method, original))
            setattr(cls, method, self._timed(original, piece))

    def _timed(self, fn, piece: str):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.calls.setdefault(piece, []).append(time.perf_counter() - t0)
        return wrapper

    def restore(self) -> None:
        """Put the original methods back."""
        for cls, method, original in self._patched:
            setattr(cls, method, original)


def bench_one(path: Path, repeats: int, pieces: bool = False) -> dict:
    """Best-of-`repeats` solve times and final costs of both optimisers on one g2o file."""
    import gtsam

    from vslam.backend.g2o_io import read_g2o
    from vslam.backend.gauss_newton import optimize

    graph = read_g2o(path)
    graph.fix(graph.node_ids[0])
    is3d = graph.dim == 3
    g, v = gtsam.readG2o(str(path), is3d)
    first = graph.node_ids[0]
    if is3d:
        g.add(gtsam.PriorFactorPose3(first, v.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        g.add(gtsam.PriorFactorPose2(first, v.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    ours_t, theirs_t, ours_cpu, theirs_cpu = [], [], [], []
    best_pieces: dict[str, list[float]] = {}
    for _ in range(repeats):
        timer = PieceTimer() if pieces else None
        t0, c0 = time.perf_counter(), time.process_time()
        ours = optimize(graph, solver="gn")  # includes building the sparse pattern and the ordering
        ours_t.append(time.perf_counter() - t0)
        ours_cpu.append(time.process_time() - c0)
        if timer is not None:
            timer.restore()
            if ours_t[-1] == min(ours_t):
                best_pieces = timer.calls
        params = gtsam.GaussNewtonParams()
        params.setRelativeErrorTol(1e-5)
        params.setAbsoluteErrorTol(1e-5)
        t0, c0 = time.perf_counter(), time.process_time()
        opt = gtsam.GaussNewtonOptimizer(g, v, params)
        res = opt.optimize()
        theirs_t.append(time.perf_counter() - t0)
        theirs_cpu.append(time.process_time() - c0)
    return {
        "graph": path.stem,
        "ours_cpu_s": min(ours_cpu),
        "gtsam_cpu_s": min(theirs_cpu),
        "nodes": graph.num_nodes,
        "edges": graph.num_edges,
        "ours_cost": ours.final_cost,
        "gtsam_cost": g.error(res),
        "ours_iterations": ours.iterations,
        "gtsam_iterations": opt.iterations(),
        "ours_s": min(ours_t),
        "gtsam_s": min(theirs_t),
        "pieces": best_pieces,
    }


def bench_office3d(repeats: int) -> dict:
    """Best-of-`repeats` Gauss-Newton solve times, ours vs GTSAM's, on the generated indefinite 3-D graph."""
    import tempfile

    import gtsam

    from vslam.backend.chordal import chordal_initialization
    from vslam.backend.g2o_io import read_g2o_checked, write_g2o
    from vslam.backend.gauss_newton import optimize
    from vslam.backend.gtsam_backend import build_factor_graph, pose_values
    from vslam.backend.synthetic_graphs import office_grid_3d

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "office3d.g2o"
        write_g2o(path, office_grid_3d(5750, seed=0, size=11))
        graph, report = read_g2o_checked(path)
    graph.fix(graph.node_ids[0])
    graph.set_poses(chordal_initialization(graph))
    fg, values = build_factor_graph(graph), pose_values(graph)  # the repaired matrices, a prior on node 0
    ours_t, theirs_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ours = optimize(graph, solver="gn")
        ours_t.append(time.perf_counter() - t0)
        params = gtsam.GaussNewtonParams()
        params.setRelativeErrorTol(1e-5)
        params.setAbsoluteErrorTol(1e-5)
        t0 = time.perf_counter()
        opt = gtsam.GaussNewtonOptimizer(fg, values, params)
        res = opt.optimize()
        theirs_t.append(time.perf_counter() - t0)
    gap = max(float(np.linalg.norm(res.atPose3(n).translation() - ours.poses[k, :3, 3]))
              for k, n in enumerate(graph.node_ids))
    return {
        "graph": f"office3d ({len(report.repaired_edges)} repaired)", "nodes": graph.num_nodes,
        "edges": graph.num_edges, "ours_cost": ours.final_cost, "gtsam_cost": fg.error(res),
        "ours_iterations": ours.iterations, "gtsam_iterations": opt.iterations(), "ours_s": min(ours_t),
        "gtsam_s": min(theirs_t), "pieces": {}, "max_position_gap_m": gap,
    }


def bench_gnc_manhattan(num_poses: int = 10000, num_false: int = 500, probability: float = 0.95) -> dict:
    """One GNC run each, ours vs GTSAM's, on a generated Manhattan world with random false loops."""
    from vslam.backend.gauss_newton import optimize
    from vslam.backend.gnc import gnc_optimize
    from vslam.backend.gtsam_backend import optimize_gtsam
    from vslam.backend.synthetic_graphs import manhattan_world, with_false_loops

    clean = manhattan_world(num_poses, seed=1)
    optimum = optimize(clean).poses
    graph = with_false_loops(clean, num_false, seed=2)
    is_false = np.arange(graph.num_edges) >= clean.num_edges

    def rmse(poses: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((poses[:, :2, 2] - optimum[:, :2, 2]) ** 2, axis=1))))

    rows = {}
    for name, run in (
        ("ours", lambda: gnc_optimize(graph, probability=probability)),
        ("gtsam", lambda: optimize_gtsam(graph, solver="gn", gnc=True, gnc_probability=probability)),
    ):
        t0 = time.perf_counter()
        res = run()
        rows[name] = {
            "s": time.perf_counter() - t0, "rmse": rmse(res.poses),
            "false_kept": int(np.count_nonzero(res.inliers[is_false])),
            "true_rejected": int(np.count_nonzero(~res.inliers[~is_false])),
        }
    return {"graph": f"manhattan{num_poses // 1000}k+{num_false}", "nodes": graph.num_nodes,
            "edges": graph.num_edges, **rows}


def geometric_mean(values: list[float]) -> float:
    """Geometric mean of positive numbers."""
    return float(np.exp(np.mean(np.log(values)))) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table; returns the exit status."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of .g2o files")
    ap.add_argument("--repeats", type=int, default=3, help="best of N runs")
    ap.add_argument("--pieces", action="store_true", help="also print where our time goes (ms per call)")
    ap.add_argument("--skip-generated", action="store_true",
                    help="leave out the generated graphs (office3d, manhattan10k+500 GNC: GTSAM's GNC takes minutes)")
    ap.add_argument("graphs", nargs="*", help="graph names (default: every .g2o in --data)")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"bench_backend: data folder {args.data} not found (pass --data)", file=sys.stderr)
        return 2
    paths = [args.data / f"{n}.g2o" for n in args.graphs] if args.graphs else sorted(args.data.glob("*.g2o"))
    print("| graph | poses / edges | our final cost | GTSAM final cost | our iters | GTSAM iters | "
          "ours (s) | GTSAM (s) | ratio ours/GTSAM | CPU ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for p in paths:
        r = bench_one(p, args.repeats, args.pieces)
        rows.append(r)
        print(f"| {r['graph']} | {r['nodes']} / {r['edges']} | {r['ours_cost']:.9g} | {r['gtsam_cost']:.9g} | "
              f"{r['ours_iterations']} | {r['gtsam_iterations']} | {r['ours_s']:.3f} | {r['gtsam_s']:.3f} | "
              f"{r['ours_s'] / r['gtsam_s']:.2f} | {r['ours_cpu_s'] / r['gtsam_cpu_s']:.2f} |", flush=True)
    print(f"\ngeometric mean of the ratios ours/GTSAM over {len(rows)} graphs: "
          f"{geometric_mean([r['ours_s'] / r['gtsam_s'] for r in rows]):.2f} (wall), "
          f"{geometric_mean([r['ours_cpu_s'] / r['gtsam_cpu_s'] for r in rows]):.2f} (CPU)", flush=True)
    if not args.skip_generated:
        r = bench_office3d(args.repeats)
        print("\n| generated graph | poses / edges | our final cost | GTSAM final cost | our iters | GTSAM iters | "
              "ours (s) | GTSAM (s) | ratio ours/GTSAM | max position gap (m) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        print(f"| {r['graph']} | {r['nodes']} / {r['edges']} | {r['ours_cost']:.9g} | {r['gtsam_cost']:.9g} | "
              f"{r['ours_iterations']} | {r['gtsam_iterations']} | {r['ours_s']:.3f} | {r['gtsam_s']:.3f} | "
              f"{r['ours_s'] / r['gtsam_s']:.2f} | {r['max_position_gap_m']:.2e} |", flush=True)
        g = bench_gnc_manhattan()
        print("\n| GNC graph | poses / edges | ours (s) | GTSAM GNC (s) | ratio ours/GTSAM | our RMSE (m) | "
              "GTSAM RMSE (m) | false kept ours / GTSAM | true rejected ours / GTSAM |")
        print("|---|---|---|---|---|---|---|---|---|")
        o, t = g["ours"], g["gtsam"]
        print(f"| {g['graph']} | {g['nodes']} / {g['edges']} | {o['s']:.1f} | {t['s']:.1f} | {o['s'] / t['s']:.2f} | "
              f"{o['rmse']:.2e} | {t['rmse']:.2e} | {o['false_kept']} / {t['false_kept']} | "
              f"{o['true_rejected']} / {t['true_rejected']} |", flush=True)
    if args.pieces:
        print("\nOur time per piece, best run (ms per call x calls):")
        print("| graph | total (ms) | " + " | ".join(PIECES) + " |")
        print("|---|---|" + "---|" * len(PIECES))
        for r in rows:
            cells = []
            for piece in PIECES:
                calls = r["pieces"].get(piece, [])
                cells.append(f"{1e3 * sum(calls) / len(calls):.2f} x {len(calls)}" if calls else "-")
            print(f"| {r['graph']} | {1e3 * r['ours_s']:.1f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
