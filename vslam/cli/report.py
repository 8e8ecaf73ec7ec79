"""`vslam report RUN_DIR`: rebuild a run's report.html from its files."""

from __future__ import annotations

import argparse

from vslam.cli.common import add_command


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam report`."""
    p = add_command(
        subparsers, "report",
        help="rebuild report.html of a finished run",
        description="Write RUN_DIR/report.html from the run's files (frames.csv, summary.json, timing.json, "
        "keyframes.g2o, map.ply, and metrics.json with its plots, mesh_view.png when present): summary, top view "
        "with keyframes, loop edges and lost frames over the greyed map points, per-frame tracking, keyframe and "
        "stage-time plots, the dense mesh and the evaluation. `vslam run` writes it at the end of every run.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="output folder of a `vslam run`")
    return p


def main(args: argparse.Namespace) -> int:
    """Write the report and print its path."""
    from vslam.viz.run_report import write_run_report

    print(write_run_report(args.run_dir))
    return 0
