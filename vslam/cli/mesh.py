"""`vslam mesh RUN_DIR`: dense mesh of a finished run's keyframes (StereoSGBM + left-right check, TSDF fusion)."""

from __future__ import annotations

import argparse

from vslam.cli.common import add_command, require


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam mesh`."""
    p = add_command(
        subparsers, "mesh",
        help="dense mesh of a finished run (mesh.ply, dense_points.ply, mesh_view.png)",
        description="Re-read the keyframes of the run in RUN_DIR from its sequence (the path summary.json "
        "records, or --sequence), compute a disparity per keyframe with OpenCV's StereoSGBM, keep the pixels that "
        "pass a left-right consistency check, correct by the run's disparity offset, and fuse the depths with the "
        "run's final (loop-corrected) keyframe poses of keyframes.g2o into Open3D's ScalableTSDFVolume. Writes "
        "into RUN_DIR: mesh.ply (triangle mesh, vertex colours, world frame of the trajectory), dense_points.ply "
        "(the fused surface as points), mesh_view.png (two rendered views) and dense.json (counts, settings, "
        "time), and rebuilds report.html with the picture.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="output folder of a finished `vslam run`")
    p.add_argument("--sequence", metavar="PATH", default=None,
                   help="the run's sequence folder, when it moved since the run")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="YAML with a `dense:` section (default: the run's config.yaml, then the defaults)")
    p.add_argument("--voxel", metavar="M", type=float, default=None, help="TSDF voxel edge in metres (default 0.05)")
    p.add_argument("--depth-max", metavar="M", type=float, default=None,
                   help="depths beyond are not fused (default 25 m)")
    p.add_argument("--stride", metavar="K", type=int, default=None, help="fuse every K-th keyframe (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(args: argparse.Namespace) -> int:
    """Build the mesh and print where it is."""
    from pathlib import Path

    from vslam.config import load_config
    from vslam.dense.run_mesh import mesh_run
    from vslam.viz.run_report import write_run_report

    run_dir = Path(args.run_dir)
    require(run_dir.is_dir(), f"{run_dir}: no such run folder; pass the -o folder of a `vslam run`")
    dense: dict = {}
    if args.voxel is not None:
        require(args.voxel > 0, f"--voxel {args.voxel}: give a positive size in metres")
        dense["voxel_m"] = args.voxel
    if args.depth_max is not None:
        require(args.depth_max > 0, f"--depth-max {args.depth_max}: give a positive depth in metres")
        dense["depth_max_m"] = args.depth_max
    if args.stride is not None:
        require(args.stride >= 1, f"--stride {args.stride}: give a positive keyframe step")
        dense["keyframe_stride"] = args.stride
    config = args.config
    if config is None and (run_dir / "config.yaml").is_file():
        config = run_dir / "config.yaml"
    cfg = load_config(config, {"dense": dense})
    paths = mesh_run(run_dir, params=cfg.dense, progress=not args.no_progress, sequence_path=args.sequence)
    if (run_dir / "frames.csv").is_file():
        paths["report_html"] = write_run_report(run_dir)
    import json

    d = json.loads(paths["dense"].read_text())
    print(f"{d['keyframes']} keyframes fused: {d['vertices']} vertices, {d['triangles']} triangles, "
          f"{d['dense_points']} dense points ({d['seconds_per_keyframe']:.2f} s per keyframe)")
    for name in sorted(paths):
        print(f"  {paths[name]}")
    return 0
