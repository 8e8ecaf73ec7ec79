"""`vslam eval GT EST -o DIR`: APE, RPE and the KITTI metric of a trajectory against ground truth, with reports."""

from __future__ import annotations

import argparse

from vslam.cli.common import add_command, require

FORMATS = ("kitti", "tum", "euroc")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `vslam eval` and its options."""
    p = add_command(
        subparsers, "eval",
        help="evaluate an estimated trajectory against ground truth (APE, RPE, KITTI metric)",
        description="Evaluate an estimated trajectory against ground truth: APE after alignment, RPE, and the KITTI "
        "odometry metric, with the numbers evo and the KITTI devkit compute. Writes metrics.json, report.md (with PNG "
        "plots) and a self-contained report.html into the output folder. KITTI pose files carry no timestamps and "
        "are associated by index (equal pose counts); TUM/EuRoC files are associated by timestamp.",
    )
    p.add_argument("gt", metavar="GT", help="ground-truth trajectory file")
    p.add_argument("est", metavar="EST", help="estimated trajectory file")
    p.add_argument("--gt-format", choices=FORMATS, help="format of GT (default: detected from the file)")
    p.add_argument("--est-format", choices=FORMATS, help="format of EST (default: detected from the file)")
    p.add_argument("--gt-times", metavar="FILE", help="timestamps (one per line) for a KITTI-format GT")
    p.add_argument("--est-times", metavar="FILE", help="timestamps (one per line) for a KITTI-format EST")
    p.add_argument(
        "--align",
        choices=("none", "se3", "sim3", "origin"),
        default="se3",
        help="alignment of EST to GT before APE: Umeyama SE(3) or Sim(3), first pose (origin), or none "
        "(default: se3; sim3 also corrects the scale for RPE and KITTI)",
    )
    p.add_argument("--delta", type=float, default=1, help="RPE pair spacing (default: 1)")
    p.add_argument("--delta-unit", choices=("frames", "m"), default="frames", help="unit of --delta (default: frames)")
    p.add_argument("--all-pairs", action="store_true", help="RPE over all pairs at distance delta, not consecutive")
    p.add_argument(
        "--pairs-from-reference", action="store_true", help="choose RPE pairs on GT instead of EST (evo's option)"
    )
    p.add_argument(
        "--legacy-path-pairs",
        action="store_true",
        help="metre-based RPE pairs as older evo releases chose them (first pair not at pose 0); reproduces the "
        "result files in evo's test data",
    )
    p.add_argument(
        "--kitti",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="compute the KITTI odometry metric (default: when GT is longer than 100 m)",
    )
    p.add_argument(
        "--max-time-diff", type=float, default=0.01, help="max timestamp difference for association, s (default: 0.01)"
    )
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder for metrics.json and reports")
    return p


def main(args: argparse.Namespace) -> int:
    """Read both files, evaluate, write the results and print a short summary."""
    from pathlib import Path

    from vslam.evaluation import evaluate, write_results
    from vslam.evaluation.report import format_summary
    from vslam.trajectory import detect_format, read_trajectory

    gt_fmt = args.gt_format or detect_format(args.gt)
    est_fmt = args.est_format or detect_format(args.est)
    require(not (args.gt_times and gt_fmt != "kitti" or args.est_times and est_fmt != "kitti"),
            "--gt-times/--est-times apply to KITTI-format files only; TUM and EuRoC carry timestamps")
    gt = read_trajectory(args.gt, gt_fmt, timestamps=args.gt_times)
    est = read_trajectory(args.est, est_fmt, timestamps=args.est_times)
    untimed = (gt_fmt == "kitti" and not args.gt_times) or (est_fmt == "kitti" and not args.est_times)
    metrics = evaluate(
        gt,
        est,
        align=args.align,
        delta=args.delta,
        delta_unit=args.delta_unit,
        all_pairs=args.all_pairs,
        kitti=args.kitti,
        max_time_diff=args.max_time_diff,
        association="index" if untimed else "timestamps",
        pairs_from="reference" if args.pairs_from_reference else "estimate",
        legacy_path_pairs=args.legacy_path_pairs,
    )
    title = f"{Path(args.est).name} vs {Path(args.gt).name}"
    paths = write_results(args.output, gt, est, metrics, title=title)
    print(f"{Path(args.est).name} ({est_fmt}, {len(est)} poses) vs {Path(args.gt).name} ({gt_fmt}, {len(gt)} poses)")
    print(format_summary(metrics))
    print(f"results: {paths['metrics']}, {paths['report_html']}")
    return 0
