"""`vslam calibrate`: calibrate a stereo rig from chessboard or ChArUco image pairs; writes calib.yaml and a report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vslam.cli.common import add_command, require

EPILOG = """\
outputs in OUT/:
  calib.yaml          intrinsics K/D of both cameras, R and T (x_right = R x_left + T, metres), rectification
                      R1 R2 P1 P2 Q (cv2.stereoRectify, alpha=0), image size, RMS; the folder loader reads it
  calib.txt           KITTI-style P0:/P1: of the rectified cameras (P1[0,3] = -fx * baseline)
  report.json         pairs detected/used, RMS per camera and stereo, baseline, rectified vertical error,
                      per-view errors and flagged outlier views, the corner refinement chosen per view
                      (window, method, board-fit residual), board tilts and image coverage, warnings
  rectified_pair.png  a rectified pair side by side with horizontal lines: features must sit on the same line

examples:
  vslam calibrate --left 'shots/left*.png' --right 'shots/right*.png' --board 9x6 --square 0.025 -o calib/myrig
  vslam calibrate --left 'L/*.png' --right 'R/*.png' --charuco --board 7x5 --square 0.04 --marker 0.03 \\
      --dictionary DICT_4X4_50 --drop-worst 2 -o calib/myrig
"""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam calibrate` and its options."""
    p = add_command(
        subparsers, "calibrate",
        help="calibrate a stereo rig from board image pairs",
        description="Calibrate a stereo camera from pairs of images of a chessboard (or ChArUco board): "
        "per-camera intrinsics, then stereo extrinsics with the intrinsics fixed, then rectification. "
        "Images are paired by the sorted order of the two globs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--left", required=True, nargs="+", metavar="GLOB",
                   help="left-camera images: a quoted glob, a folder, or files (paired with --right by sorted name)")
    p.add_argument("--right", required=True, nargs="+", metavar="GLOB",
                   help="right-camera images: a quoted glob, a folder, or files")
    p.add_argument("--board", required=True, metavar="COLSxROWS",
                   help="chessboard: inner corners, e.g. 9x6; ChArUco: squares, e.g. 7x5")
    p.add_argument("--square", required=True, type=float, metavar="SIZE_M",
                   help="side of one board square in metres (sets the scale of the baseline)")
    p.add_argument("--charuco", action="store_true", help="the board is a ChArUco board (needs --marker)")
    p.add_argument("--marker", type=float, metavar="SIZE_M", help="ChArUco marker side in metres")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary (default: %(default)s)")
    p.add_argument("--legacy-charuco", action="store_true",
                   help="ChArUco board made by OpenCV < 4.6 or calib.io with an even number of rows")
    p.add_argument("--drop-worst", type=int, default=0, metavar="K",
                   help="drop the K pairs with the largest stereo error and calibrate again (default: 0)")
    p.add_argument("--refine-intrinsics", action="store_true",
                   help="let the stereo step refine the intrinsics too (default: keep the per-camera ones fixed)")
    p.add_argument("--min-pairs", type=int, default=5, metavar="N",
                   help="fewest usable pairs to accept (default: %(default)s; 15-30 recommended)")
    p.add_argument("-o", "--out", required=True, type=Path, metavar="OUT", help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(args: argparse.Namespace) -> int:
    """Run the calibration and print a short summary; VslamError for user errors."""
    from vslam.calibration.boards import Board, parse_board_size
    from vslam.calibration.rig import calibrate_rig

    require(args.drop_worst >= 0, f"--drop-worst {args.drop_worst}: must be 0 or more")
    require(args.marker is None or args.charuco, "--marker is only for ChArUco boards; add --charuco")
    cols, rows = parse_board_size(args.board)
    board = Board(cols, rows, args.square, charuco=args.charuco, marker_m=args.marker, dictionary=args.dictionary,
                  legacy_charuco=args.legacy_charuco)
    _, rep = calibrate_rig(args.left, args.right, board, args.out, drop_worst=args.drop_worst,
                           refine_intrinsics=args.refine_intrinsics, min_pairs=args.min_pairs,
                           progress=not args.quiet)
    print(
        f"pairs used {rep['pairs_used']} (board in both images: {rep['pairs_detected']} of {rep['pairs_total']})\n"
        f"RMS reprojection error: left {rep['rms_left_px']:.3f} px, right {rep['rms_right_px']:.3f} px, "
        f"stereo {rep['rms_px']:.3f} px\n"
        f"baseline {rep['baseline_m']:.5f} m; rectified vertical error mean "
        f"{rep['rectified_vertical_error_mean_px']:.3f} px, max {rep['rectified_vertical_error_max_px']:.3f} px"
    )
    flagged = rep["outliers"]["stereo"]
    if flagged:
        print(f"outlier pairs ({rep['outlier_rule']}): {', '.join(flagged)}; consider --drop-worst {len(flagged)}")
    for w in rep["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {args.out / 'calib.yaml'}, calib.txt, report.json, rectified_pair.png")
    return 0
