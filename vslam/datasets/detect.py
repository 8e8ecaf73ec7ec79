"""Tell a sequence's format from its path, and open it as a Sequence."""

from __future__ import annotations

import importlib
from pathlib import Path

from vslam.datasets.base import Sequence
from vslam.errors import VslamError

# format name -> (module, class) under vslam.datasets; imported on use so that one format's needs stay its own.
FORMATS: dict[str, tuple[str, str]] = {
    "kitti_odometry": ("vslam.datasets.kitti_odometry", "KittiOdometry"),
    "kitti_raw": ("vslam.datasets.kitti_raw", "KittiRaw"),
    "euroc": ("vslam.datasets.euroc", "Euroc"),
    "folder": ("vslam.datasets.folder", "StereoFolder"),
}


def detect_dataset_format(path: str | Path) -> str:
    """'kitti_odometry', 'kitti_raw', 'euroc' or 'folder' from the files found at `path`."""
    p = Path(path)
    if not p.exists():
        raise VslamError(f"{p}: sequence folder not found; check the path")
    if not p.is_dir():
        raise VslamError(f"{p}: is a file, not a sequence folder; pass the folder that holds the images")
    if (p / "mav0").is_dir() or ((p / "cam0" / "sensor.yaml").is_file() and (p / "cam1").is_dir()):
        return "euroc"
    if (p / "image_00").is_dir():
        return "kitti_raw"
    if (p / "calib.txt").is_file() or (p / "image_0").is_dir() or (p / "image_2").is_dir() or (p / "sequences").is_dir():
        return "kitti_odometry"
    if (p / "left").is_dir() and (p / "right").is_dir():
        return "folder"
    drives = [d for d in p.iterdir() if d.is_dir() and (d / "image_00").is_dir()]
    if drives:
        names = ", ".join(sorted(d.name for d in drives))
        raise VslamError(f"{p} is a KITTI raw date folder with drives {names}; pass one drive folder")
    raise VslamError(
        f"{p}: cannot tell the sequence format (expected mav0/ for EuRoC, image_00/ for KITTI raw, calib.txt and "
        "image_0/ for KITTI odometry, or left/, right/ and calib.yaml for a folder); pass --format "
        f"{'|'.join(FORMATS)}"
    )


def open_sequence(path: str | Path, fmt: str | None = None, gt: str | Path | None = None) -> Sequence:
    """Open the stereo sequence at `path` (format detected unless `fmt` is given); `gt` an optional pose file."""
    if fmt is None:
        fmt = detect_dataset_format(path)
    elif not Path(path).is_dir():
        raise VslamError(f"{path}: sequence folder not found; check the path")
    if fmt not in FORMATS:
        raise VslamError(f"unknown sequence format {fmt!r}; use one of {', '.join(FORMATS)}")
    module, cls = FORMATS[fmt]
    return getattr(importlib.import_module(module), cls)(path, gt=gt)
