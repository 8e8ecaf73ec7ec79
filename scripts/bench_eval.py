"""Time our APE and RPE against evo's Python API on KITTI 00 (ORB-SLAM2), same files, same process.

Usage: python scripts/bench_eval.py [--data ../shared/data/trajectories] [--repeats 7]
Prints the best-of-N time of each side, the ratio ours/evo (< 1: ours faster) and that both give the same numbers.
Timings on a shared machine are indicative only.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from pathlib import Path

import numpy as np

from vslam.evaluation import align_trajectory, evaluate
from vslam.evaluation.metrics import ape_translation, relative_errors, rpe_pairs
from vslam.evaluation.stats import error_statistics
from vslam.trajectory import read_trajectory

ROOT = Path(__file__).resolve().parents[1]


def best_time(fn, repeats: int, setup=None) -> tuple[float, object]:
    """Best wall time (s) of fn(setup()) over repeats and the last result; setup runs outside the timer."""
    best, result = np.inf, None
    for _ in range(repeats):
        arg = setup() if setup else None
        t0 = time.perf_counter()
        result = fn(arg) if setup else fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    """Run the comparison and print one line per metric."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "trajectories"))
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    from evo.core import metrics
    from evo.core.units import Unit
    from evo.tools import file_interface

    folder = Path(args.data)
    gt = read_trajectory(folder / "KITTI_00_gt.txt", "kitti")
    est = read_trajectory(folder / "KITTI_00_ORB.txt", "kitti")
    evo_gt = file_interface.read_kitti_poses_file(str(folder / "KITTI_00_gt.txt"))
    evo_est = file_interface.read_kitti_poses_file(str(folder / "KITTI_00_ORB.txt"))

    def ours_ape():
        aligned, _ = align_trajectory(gt, est, "se3")
        return error_statistics(ape_translation(gt.poses, aligned.poses))["rmse"]

    def evo_ape(e):
        e.align(evo_gt)  # evo aligns in place: each repeat gets a fresh copy (made outside the timer)
        m = metrics.APE(metrics.PoseRelation.translation_part)
        m.process_data((evo_gt, e))
        return m.get_all_statistics()["rmse"]

    def ours_rpe(delta, unit):
        def run():
            pairs = rpe_pairs(est.poses, delta, unit)
            E = relative_errors(gt.poses, est.poses, pairs)
            return error_statistics(np.linalg.norm(E[:, :3, 3], axis=1))["rmse"]

        return run

    def evo_rpe(delta, unit):
        def run():
            m = metrics.RPE(metrics.PoseRelation.translation_part, delta, unit, all_pairs=False)
            m.process_data((evo_gt, evo_est))
            return m.get_all_statistics()["rmse"]

        return run

    cases = [
        ("APE SE(3) translation", lambda: best_time(ours_ape, args.repeats),
         lambda: best_time(evo_ape, args.repeats, setup=lambda: copy.deepcopy(evo_est))),
        ("RPE translation, 10 m", lambda: best_time(ours_rpe(10, "m"), args.repeats),
         lambda: best_time(evo_rpe(10, Unit.meters), args.repeats)),
        ("RPE translation, 1 frame", lambda: best_time(ours_rpe(1, "frames"), args.repeats),
         lambda: best_time(evo_rpe(1, Unit.frames), args.repeats)),
    ]
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"KITTI 00, ORB-SLAM2 vs ground truth ({len(gt)} poses), best of {args.repeats}; load average {load}")
    print(f"{'metric':28s} {'ours (ms)':>10s} {'evo (ms)':>10s} {'ours/evo':>9s}  rmse ours / evo")
    for name, ours, theirs in cases:
        t_ours, v_ours = ours()
        t_evo, v_evo = theirs()
        ratio = t_ours / t_evo
        print(f"{name:28s} {1e3 * t_ours:10.2f} {1e3 * t_evo:10.2f} {ratio:9.3f}  {v_ours:.12g} / {v_evo:.12g}")
    t_full, _ = best_time(lambda: evaluate(gt, est, delta=10, delta_unit="m", kitti=True), args.repeats)
    print(f"full evaluate() (APE trans+rot, RPE 10 m trans+rot, KITTI metric): {1e3 * t_full:.2f} ms")


if __name__ == "__main__":
    main()
