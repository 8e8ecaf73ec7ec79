"""Convert a KITTI raw calib_cam_to_cam.txt (unrectified cameras) into vslam's calib.yaml format.

usage: python calib/convert_kitti.py CALIB_CAM_TO_CAM.TXT OUT.yaml [--left 00 --right 01]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vslam.calibration.calib_file import read_kitti_cam_to_cam
from vslam.datasets.calib_yaml import write_calib_yaml
from vslam.errors import VslamError

ATTRIBUTION = (
    "KITTI raw {date} calib_cam_to_cam.txt, cameras {left} (left) and {right} (right); "
    "A. Geiger, P. Lenz, C. Stiller, R. Urtasun, 'Vision meets Robotics: The KITTI Dataset', IJRR 2013; "
    "CC BY-NC-SA 3.0. Rectification recomputed with cv2.stereoRectify at the raw image size."
)


def main(argv: list[str] | None = None) -> int:
    """Convert and write the file; exit status 2 on a user error."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cam_to_cam", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--left", default="00", help="KITTI camera id of the left camera (default 00, grey left)")
    p.add_argument("--right", default="01", help="KITTI camera id of the right camera (default 01, grey right)")
    args = p.parse_args(argv)
    try:
        calib = read_kitti_cam_to_cam(args.cam_to_cam, args.left, args.right)
    except VslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    date = args.cam_to_cam.resolve().parent.name
    calib.extra = {"source": ATTRIBUTION.format(date=date, left=args.left, right=args.right)}
    write_calib_yaml(args.out, calib)
    print(f"wrote {args.out}: baseline {calib.baseline_m:.5f} m, rectified fx {calib.P1[0, 0]:.3f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
