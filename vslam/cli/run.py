"""`vslam run SEQUENCE -o OUT`: stereo visual odometry over a sequence, trajectories and keyframe graph on disk."""

from __future__ import annotations

import argparse

from vslam.blas_threads import single_threaded_blas
from vslam.cli.common import add_command, add_sequence_options, require


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam run`."""
    p = add_command(
        subparsers, "run",
        help="run stereo SLAM (front-end, loop closure, pose graph) on a sequence",
        description="Run the stereo front-end (ORB features, stereo matching, map-point tracking, PnP RANSAC, "
        "robust stereo refinement, keyframes, windowed bundle adjustment) over SEQUENCE, with loop closure on the "
        "keyframes (bag-of-words place recognition, geometric verification, keyframe pose graph optimised by "
        "Gauss-Newton with a robust kernel on loop edges) unless --no-loop, and write into OUT: "
        "trajectory.kitti.txt and trajectory.tum (one pose T_w_c per frame, written as it goes with the loop "
        "corrections known then, rewritten at the end with the final ones), keyframes.g2o (optimised keyframe "
        "poses, odometry edges with information from the refinement Hessian x loop.odometry_information_scale, "
        "loop edges), map.ply (map points in the world frame), colmap/ (COLMAP model of the keyframes), "
        "timing.json (median/mean ms per frame and per stage), config.yaml (the full configuration used), "
        "summary.json (frames, keyframes, frames reported lost, frames skipped, loops, the sequence's path and camera), "
        "report.html (every run: summary, top view with keyframes, loop edges and lost frames, per-frame plots; "
        "`vslam report OUT` rebuilds it), and, when ground truth exists, metrics.json, metrics_sim3.json and the "
        "evaluator's section in the report. --dense adds a dense mesh (as `vslam mesh OUT`), --rerun a recording "
        "for the Rerun viewer. "
        "Damaged frames (unreadable, truncated or wrong-size images, a left image without its right one) are "
        "skipped with a warning (pose from the constant-velocity model, listed in summary.json and frames.csv) "
        "unless --strict; more than --max-skipped of the frames skipped stops the run (exit 2). Ctrl-C or SIGTERM "
        "stops at the next frame and writes every output for the frames done (summary.json: interrupted), exit "
        "status 130 or 143. Outputs other than the streamed trajectories and frames.csv are written under a "
        "temporary name and renamed, so none is ever half-written.",
    )
    p.add_argument("sequence", metavar="SEQUENCE", help="sequence folder (KITTI odometry/raw drive, EuRoC, or a "
                   "folder with left/, right/ and calib.yaml)")
    p.add_argument("-o", "--output", metavar="OUT", required=True,
                   help="output folder (created if missing; one holding an earlier run's results is refused unless "
                   "--overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete an earlier run's results in OUT first (only the files vslam writes)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="YAML file overriding the defaults (same layout as the config.yaml a run writes)")
    add_sequence_options(p)
    p.add_argument("--max-frames", metavar="N", type=int, default=None, help="process only the first N frames")
    p.add_argument("--no-loop", action="store_true", help="disable loop closure (recorded in config.yaml)")
    p.add_argument("--seed", type=int, default=None, help="random seed for RANSAC (default from the config: 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true",
                   help="stop at the first damaged frame (exit 2) instead of skipping it")
    p.add_argument("--estimator", choices=("graph", "ekf"), default=None,
                   help="graph: keyframe pose graph with loop closure (default); ekf: EKF-SLAM over the pose and "
                   "at most --ekf-landmarks 3-D landmarks on the same front-end (no loop closure, no map export), "
                   "which also writes pose_covariance.txt (per-frame 6x6 pose covariance), filter.csv (per frame: "
                   "state size, updates, NIS) and, with ground truth, nees.txt and 3-sigma ellipses in the report")
    p.add_argument("--ekf-landmarks", metavar="K", type=int, default=None,
                   help="largest number of landmarks in the EKF state (default from the config: 300)")
    p.add_argument("--ekf-motion", choices=("odometry", "constant_velocity"), default=None,
                   help="EKF motion model: the front-end's frame-to-frame step as the control (default) or constant "
                   "velocity")
    p.add_argument("--max-skipped", metavar="SHARE", type=float, default=None,
                   help="largest share of the frames that may be skipped as damaged before the run stops "
                   "(0..1, default from the config: 0.2)")
    p.add_argument("--dense", action="store_true",
                   help="after the run, a dense mesh of the keyframes (as `vslam mesh OUT`): mesh.ply, "
                   "dense_points.ply, mesh_view.png (settings: config section dense)")
    p.add_argument("--no-report", action="store_true", help="no report.html")
    p.add_argument("--rerun", metavar="FILE.rrd", default=None,
                   help="record the run for the Rerun viewer into FILE.rrd (needs the extra: pip install "
                   "'vslam[viz]'): per frame the camera, the left image with its tracked features, the trajectory, "
                   "map points, loop edges; the corrected trajectory at the end. Open it with `rerun FILE.rrd`")
    p.add_argument("--rerun-spawn", action="store_true",
                   help="stream the same recording to a Rerun viewer started for it (needs the [viz] extra)")
    return p


def run_overrides(max_frames: int | None = None, no_loop: bool = False, no_progress: bool = False,
                  seed: int | None = None, strict: bool = False, max_skipped: float | None = None) -> dict:
    """The config overrides (nested dict) of `vslam run`'s common options; VslamError for an out-of-range value."""
    overrides: dict = {"run": {}, "frontend": {}}
    if max_frames is not None:
        require(max_frames >= 1, f"--max-frames {max_frames}: give a positive number of frames")
        overrides["run"]["max_frames"] = max_frames
    if no_loop:
        overrides["run"]["loop_closure"] = False
    if no_progress:
        overrides["run"]["progress"] = False
    if seed is not None:
        overrides["frontend"]["seed"] = seed
    if strict:
        overrides["run"]["strict"] = True
    if max_skipped is not None:
        require(0 <= max_skipped <= 1, f"--max-skipped {max_skipped}: give a share between 0 and 1")
        overrides["run"]["max_skipped_share"] = max_skipped
    return overrides


def run_sequence(sequence: str, output: str, config: str | None = None, overrides: list[dict] | None = None,
                 fmt: str | None = None, gt: str | None = None, overwrite: bool = False, stop=None, recorder=None):
    """What `vslam run` does: the config (defaults, the YAML file `config`, then each nested dict of `overrides`
    in turn), the sequence, then the pipeline of run.estimator (graph or ekf) into `output`. Every input is checked
    before the first frame. `stop` (a pipeline.StopRequest or any object with `requested` and `signum`) ends the
    run at the next frame (outputs written, Interrupted raised); `recorder`: a Rerun recorder (graph only).
    Returns (the Config used, the RunSummary)."""
    from vslam.config import load_config
    from vslam.datasets import open_sequence
    from vslam.pipeline import run_pipeline

    merged: dict = {}
    for o in overrides or []:
        _merge(merged, o)
    cfg = load_config(config, merged)
    seq = open_sequence(sequence, fmt=fmt, gt=gt)
    if cfg.run.estimator == "ekf":
        from vslam.ekf_pipeline import run_ekf_pipeline

        return cfg, run_ekf_pipeline(seq, output, cfg, stop=stop, overwrite=overwrite)
    return cfg, run_pipeline(seq, output, cfg, stop=stop, overwrite=overwrite, recorder=recorder)


def _merge(into: dict, more: dict) -> None:
    """Merge nested dict `more` into `into` (later values win, sub-dicts merged)."""
    for k, v in more.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def main(args: argparse.Namespace) -> int:
    """Run the pipeline and print where the results are."""
    # Before numpy loads. The front-end's linear algebra is many small products: BLAS worker threads only spin
    # (measured: about twice the CPU time per frame with BA on the 2-core machine, for a slower wall-clock time).
    single_threaded_blas()
    from vslam import child_start  # standard library only: the children start before the heavy imports

    if args.estimator != "ekf":  # the graph estimator's bundle-adjustment child
        from vslam.params import MapParams

        child_start.start_bundle_child_early(MapParams().ba_nice)
    if not args.no_report:
        child_start.start_report_child_early()
    try:
        return _run(args)
    finally:
        child_start.discard_early_children()  # not taken (the EKF, a config without them, an error): they exit


def _run(args: argparse.Namespace) -> int:
    """`vslam run` after the child's start: the run, and what it prints."""
    from vslam.pipeline import StopRequest

    overrides = run_overrides(args.max_frames, args.no_loop, args.no_progress, args.seed, args.strict,
                              args.max_skipped)
    if args.dense:
        overrides["run"]["dense"] = True
    if args.no_report:
        overrides["run"]["report"] = False
    recorder = None
    if args.rerun is not None or args.rerun_spawn:
        from vslam.viz.rerun_log import RerunRecorder

        recorder = RerunRecorder.open(args.rerun, spawn=args.rerun_spawn)
    if args.estimator is not None:
        overrides["run"]["estimator"] = args.estimator
    if args.ekf_landmarks is not None:
        require(args.ekf_landmarks >= 1, f"--ekf-landmarks {args.ekf_landmarks}: give a positive number")
        overrides.setdefault("filter", {})["max_landmarks"] = args.ekf_landmarks
    if args.ekf_motion is not None:
        overrides.setdefault("filter", {})["motion"] = args.ekf_motion
    with StopRequest() as stop:
        # Every input is checked before the first frame: config, sequence (calibration, timestamps, ground truth,
        # image size), output folder.
        cfg, s = run_sequence(args.sequence, args.output, args.config, [overrides], args.format, args.gt,
                              args.overwrite, stop, recorder)
    print(f"{s.n_frames} frames, {s.n_keyframes} keyframes, {len(s.lost_frames)} reported lost, "
          f"{s.median_ms:.1f} ms/frame median ({s.fps:.1f} fps overall)")
    if s.filter:
        print(f"EKF: {s.filter['landmarks_end']} landmarks in the state at the end (K = {s.filter['max_landmarks']}),"
              f" {s.filter['landmarks_marginalised']} marginalised")
        if "nees" in s.filter:
            ne = s.filter["nees"]
            print(f"NEES vs ground truth: {100 * ne['two_sided']:.0f} % of frames inside the 95 % chi2(6) interval, "
                  f"{100 * ne['below_upper']:.0f} % below its 95 % quantile (mean {ne['mean']:.2f}, ideal 6)")
    elif cfg.run.loop_closure:
        print(f"{s.n_loops} loop edges, {s.n_loops_accepted} kept by the robust kernel")
    off = s.disparity_offset
    if off.get("sigma_px") is not None:
        print(f"disparity offset {off['delta_px']:+.3f} +- {off['sigma_px']:.3f} px self-calibrated and applied "
              f"({len(off['windows'])} windows); to reuse it: frontend.disparity_offset.initial_px in --config")
    if s.lost_frames:
        print(f"lost frames (constant-velocity pose used): {s.lost_frames}")
    if s.skipped:
        print(f"skipped damaged frames (constant-velocity pose used, reasons in summary.json): "
              f"{[d['frame'] for d in s.skipped]}")
    if s.metrics is not None:
        from vslam.outputs import ape_rmse

        print(f"APE translation RMSE: {ape_rmse(s.metrics):.4f} m (SE(3) aligned), "
              f"{ape_rmse(s.metrics_sim3):.4f} m (Sim(3) aligned)")
    if args.rerun is not None:
        print(f"Rerun recording: {args.rerun} (open it with: rerun {args.rerun})")
    print(f"results in {s.out_dir}/:")
    for name in sorted(s.paths):
        print(f"  {s.paths[name]}")
    return 0
