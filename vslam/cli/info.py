"""`vslam info PATH`: one JSON object describing a stereo sequence (format, size, camera, ground truth, duration)."""

from __future__ import annotations

import argparse

from vslam.cli.common import add_command, add_sequence_options


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `vslam info`."""
    p = add_command(
        subparsers, "info",
        help="describe a stereo sequence as JSON",
        description="Print one JSON object about the stereo sequence at PATH: format, frames, width, height, "
        "fx, fy, cx, cy (rectified left camera, pixels), baseline_m, has_ground_truth, duration_s "
        "(last minus first timestamp).",
    )
    p.add_argument("path", metavar="PATH", help="sequence folder (KITTI odometry/raw drive, EuRoC, or left/+right/+calib.yaml)")
    add_sequence_options(p)
    return p


def sequence_info(seq) -> dict:
    """The JSON-ready summary of a Sequence (pixels, metres, seconds)."""
    t = seq.timestamps()
    cam = seq.camera
    return {
        "format": seq.format,
        "frames": len(seq),
        "width": int(cam.width),
        "height": int(cam.height),
        "fx": float(cam.fx),
        "fy": float(cam.fy),
        "cx": float(cam.cx),
        "cy": float(cam.cy),
        "baseline_m": float(cam.baseline),
        "has_ground_truth": seq.ground_truth is not None,
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
    }


def main(args: argparse.Namespace) -> int:
    """Print the sequence summary as one JSON line; returns 0."""
    import json

    from vslam.datasets import open_sequence

    seq = open_sequence(args.path, fmt=args.format, gt=args.gt)
    print(json.dumps(sequence_info(seq)))
    return 0
