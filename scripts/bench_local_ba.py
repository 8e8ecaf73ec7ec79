#!/usr/bin/env python
"""Benchmark: the windowed bundle adjustment (vslam.mapping.local_ba.solve_bundle) against GTSAM's
Levenberg-Marquardt on its stereo factors (vslam.mapping.gtsam_bundle), on the same windows, in the same run.

    .venv/bin/python scripts/bench_local_ba.py [SEQUENCE] [--frames 108] [--windows 12] [--repeats 3] [--converge]
                                               [--json FILE]

The windows are those `vslam run`'s front-end solves: StereoOdometry with the defaults runs on the first --frames
frames of SEQUENCE (default KITTI raw 2011_09_26 drive 0001 from ../shared/data), the bundle adjustment in this
process, and every window it solves is recorded with its start (poses, points, measurements, noise, fixed
keyframes, iterations and stopping rule of the config). --windows of them, evenly spread, are then solved again by
both solvers from the same start with the same iterations, rounds, Huber thresholds and outlier rule:
- vslam: solve_bundle, best of --repeats (wall and CPU, one BLAS thread as `vslam run` sets);
- GTSAM: build the factor graph from the window's arrays (one factor per observation, from Python), then
  LevenbergMarquardtOptimizer.optimize, once (wall and CPU, every thread of the process).
Printed per window: observations, points, free keyframes, ms of each, the ratio GTSAM / vslam, and how far GTSAM's
solution is from ours (free keyframes' translation mm and rotation deg, share of equal inlier decisions, each
solution's cost by local_ba's Huber cost). Then the medians. Windows estimating the disparity offset (the
self-calibration's solves) are not in the set.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vslam.blas_threads import single_threaded_blas  # noqa: E402

single_threaded_blas()  # before numpy loads, as `vslam run`

import numpy as np  # noqa: E402

import clip_views  # noqa: E402  (scripts/)

DEFAULT_SEQ = clip_views.RAW_0001


def record_windows(sequence: str, n_frames: int) -> tuple[list[tuple], object]:
    """Run the front-end with defaults (BA in this process, one frame at a time) on the first n_frames of
    `sequence`; the (problem, iterations, min_gain) of every window it solved, and the camera."""
    from tqdm import tqdm

    import vslam.mapping.local_mapping as local_mapping
    from vslam.config import load_config
    from vslam.datasets import open_sequence
    from vslam.odometry import StereoOdometry

    seq = open_sequence(sequence)
    cfg = load_config(None, {"frontend": {"map": {"ba_process": False, "ba_async": False}}})
    windows: list[tuple] = []
    original = local_mapping.solve_bundle

    def recording(problem, camera, iterations=8, rounds=2, lam=1e-3, min_gain=1e-3):
        windows.append((problem, iterations, min_gain))
        return original(problem, camera, iterations=iterations, rounds=rounds, lam=lam, min_gain=min_gain)

    local_mapping.solve_bundle = recording
    try:
        vo = StereoOdometry(seq.camera, cfg.frontend)
        for i in tqdm(range(min(n_frames, len(seq))), desc="recording windows", unit="frame", leave=False):
            f = seq[i]
            vo.process(f.index, f.left, f.right)
        vo.close()
    finally:
        local_mapping.solve_bundle = original
    return windows, seq.camera


def compare_window(problem, camera, iterations: int, min_gain: float, repeats: int) -> dict:
    """Both solvers on one window from its recorded start: times (ms) and agreement."""
    from vslam.geometry.se3 import se3_inverse, se3_log
    from vslam.mapping.gtsam_bundle import solve_bundle_gtsam
    from vslam.mapping.local_ba import huber_cost, observation_chi2, solve_bundle
    from vslam.tracking.motion import CHI2_MONO, CHI2_STEREO

    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        ours = solve_bundle(problem, camera, iterations=iterations, min_gain=min_gain)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    t, c = time.perf_counter(), time.process_time()
    ref = solve_bundle_gtsam(problem, camera, iterations=iterations, min_gain=min_gain)
    g_wall, g_cpu = time.perf_counter() - t, time.process_time() - c
    free = np.flatnonzero(~problem.fixed)
    d = np.array([se3_log(se3_inverse(ours.poses[k]) @ ref.poses[k]) for k in free]).reshape(-1, 6)
    delta2 = np.where(problem.stereo, CHI2_STEREO, CHI2_MONO)

    def cost(poses, points, inliers) -> float:
        """local_ba's Huber cost of a solution over its inliers."""
        return huber_cost(observation_chi2(problem, camera, poses, points)[0], delta2, inliers)

    return {
        "observations": int(len(problem.kf)), "points": int(len(problem.points)), "free_keyframes": int(len(free)),
        "vslam_ms": 1e3 * min(wall), "vslam_cpu_ms": 1e3 * min(cpu),
        "gtsam_ms": 1e3 * g_wall, "gtsam_cpu_ms": 1e3 * g_cpu,
        "gtsam_build_ms": 1e3 * ref.build_s, "gtsam_solve_ms": 1e3 * ref.solve_s,
        "gtsam_iterations": ref.iterations,
        "translation_mm": 1e3 * float(np.max(np.linalg.norm(d[:, 3:], axis=1))) if len(d) else 0.0,
        "rotation_deg": float(np.degrees(np.max(np.linalg.norm(d[:, :3], axis=1)))) if len(d) else 0.0,
        "same_inliers": float(np.mean(ours.inliers == ref.inliers)),
        "vslam_cost": cost(ours.poses, ours.points, ours.inliers),
        "gtsam_cost": cost(ref.poses, ref.points, ref.inliers),
    }


def main(argv: list[str] | None = None) -> int:
    """Record the windows, solve each with both solvers, print the table (and write --json)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence", nargs="?", default=str(DEFAULT_SEQ), help="stereo clip (default KITTI raw 0001)")
    ap.add_argument("--frames", type=int, default=108, help="front-end frames to record windows from (default 108)")
    ap.add_argument("--windows", type=int, default=12, help="windows compared, evenly spread (default 12)")
    ap.add_argument("--repeats", type=int, default=3, help="vslam solves per window, best kept (default 3)")
    ap.add_argument("--converge", action="store_true",
                    help="both solvers to convergence (100 iterations, min gain 1e-12) instead of the config's "
                         "stopping rule: the agreement of the optima (times then not the run's)")
    ap.add_argument("--json", help="write every number to this file")
    a = ap.parse_args(argv)
    from vslam.errors import VslamError

    try:
        windows, camera = record_windows(a.sequence, a.frames)
    except VslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    windows = [w for w in windows if w[0].offset is None]
    if not windows:
        print(f"error: no bundle adjustment in the first {a.frames} frames of {a.sequence}: give more frames",
              file=sys.stderr)
        return 2
    pick = np.unique(np.linspace(0, len(windows) - 1, min(a.windows, len(windows))).round().astype(int))
    print(f"{len(windows)} windows solved in {a.frames} frames of {a.sequence}; comparing {len(pick)} of them "
          f"(machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f})")
    rows = []
    head = (f"{'window':>6} {'obs':>6} {'points':>6} {'free':>4} {'vslam ms':>9} {'GTSAM ms':>9} "
            f"{'(build+solve)':>15} {'GTSAM/vslam':>11} {'dt mm':>8} {'dR deg':>8} {'same inl':>8} "
            f"{'cost vslam':>11} {'cost GTSAM':>11}")
    print(head)
    for i in pick.tolist():
        problem, iterations, min_gain = windows[i]
        if a.converge:
            iterations, min_gain = 100, 1e-12
        r = compare_window(problem, camera, iterations, min_gain, a.repeats)
        r["window"] = i
        rows.append(r)
        print(f"{i:>6} {r['observations']:>6} {r['points']:>6} {r['free_keyframes']:>4} {r['vslam_ms']:>9.1f} "
              f"{r['gtsam_ms']:>9.1f} {r['gtsam_build_ms']:>7.1f}+{r['gtsam_solve_ms']:<7.1f} "
              f"{r['gtsam_ms'] / r['vslam_ms']:>11.1f} {r['translation_mm']:>8.3f} {r['rotation_deg']:>8.5f} "
              f"{r['same_inliers']:>8.4f} {r['vslam_cost']:>11.1f} {r['gtsam_cost']:>11.1f}")

    def med(key: str) -> float:
        """Median of a column over the compared windows."""
        return float(np.median([r[key] for r in rows]))

    ratio = float(np.median([r["gtsam_ms"] / r["vslam_ms"] for r in rows]))
    cpu_ratio = float(np.median([r["gtsam_cpu_ms"] / r["vslam_cpu_ms"] for r in rows]))
    print(f"median: vslam {med('vslam_ms'):.1f} ms (CPU {med('vslam_cpu_ms'):.1f}), GTSAM {med('gtsam_ms'):.1f} ms "
          f"(CPU {med('gtsam_cpu_ms'):.1f}; build {med('gtsam_build_ms'):.1f} + solve {med('gtsam_solve_ms'):.1f}); "
          f"GTSAM / vslam {ratio:.1f} wall, {cpu_ratio:.1f} CPU")
    print(f"agreement: free keyframes within {max(r['translation_mm'] for r in rows):.3f} mm and "
          f"{max(r['rotation_deg'] for r in rows):.5f} deg; inlier decisions equal on "
          f"{100 * min(r['same_inliers'] for r in rows):.2f} % or more of the observations")
    if a.json:
        Path(a.json).write_text(json.dumps({"sequence": a.sequence, "frames": a.frames, "windows": rows,
                                            "ratio_wall": ratio, "ratio_cpu": cpu_ratio}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
